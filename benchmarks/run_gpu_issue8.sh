#!/usr/bin/env bash
# Issue 8 on the GPU machine, in stages (STAGES, default train,scaling,learning,first; one device
# call of 590 s fits train, or scaling+learning, or first+profile):
#   train:    PPO at 2048 envs (TF32 learner matmuls, 4 line-search iterations: on MJX the same
#             trajectories as Playground's 8, see envs/cheetah.py; a reset pool of 4 starts per
#             env, see wrappers.VecEnv) vs the anchor at its own default precision, raw stepping
#             on both sides at RAW_ENVS;
#   scaling:  raw stepping, ours alone, at SCALING_ENVS (where the card saturates);
#   learning: mjxrl PPO with Playground's config for 20M env steps over 3 seeds;
#   first:    time to the first update, cold / with a warm persistent cache (VARIANTS);
#   profile:  a jax.profiler trace of one PPO update (benchmarks/gpu_profile.py), once per
#             PROFILE_ADVANTAGES (default "batch minibatch": the cost of Brax's GAE timing);
#   fetchhand: raw and PPO rates on FetchPush and HandReach at 2048 envs (no anchor exists;
#             their own env defaults, PPO_SET applies).
# TRAIN_SET (default reset_pool=4) is passed to every stage as --train-set, PPO_SET (default none;
# e.g. "advantages=batch", the pre-session-8 GAE timing, or "compute_dtype=bfloat16") as --set, ENV_SET (default ls_iterations=4; add
# eulerdamp=False for Playground's exact cheetah model) as --env-set.
#   bash benchmarks/prepare_gpu_carry.sh, then run with carry [".whl", ".whl_extra"] and
#   command: STAGES=train bash benchmarks/run_gpu_issue8.sh
# TAG (default empty) is appended to the train stage's JSON name; NO_ANCHOR=1 skips the anchor there
# (a second variant on the same warm card, compared against the first call's anchor).
set -euo pipefail
source benchmarks/device_env.sh
out=${OUT:-/tmp}
stages=${STAGES:-train,scaling,learning,first}
PPO_SET_ARGS=(--set matmul_precision=high); for kv in ${PPO_SET-}; do PPO_SET_ARGS+=(--set "$kv"); done
ours=("${PPO_SET_ARGS[@]}")
for kv in ${ENV_SET-ls_iterations=4}; do ours+=(--env-set "$kv"); done
for kv in ${TRAIN_SET-reset_pool=4}; do ours+=(--train-set "$kv"); done
quiet() { grep --line-buffered -v Warning; }
if [[ $stages == *train* ]]; then
  anchor_args=(--anchor-evals 3); [[ ${NO_ANCHOR:-0} == 1 ]] && anchor_args=(--no-anchor)
  python3 -m benchmarks.train_throughput --out "$out/gpu_train_throughput${TAG-}.json" --ppo-envs 2048 \
    --raw-envs "${RAW_ENVS-2048,8192}" --raw-steps 200 --ppo-chunks 3 "${anchor_args[@]}" "${ours[@]}" 2>&1 | quiet
fi
if [[ $stages == *scaling* ]]; then
  python3 -m benchmarks.train_throughput --out "$out/gpu_raw_scaling.json" --no-anchor --ppo-envs "" \
    --raw-envs "${SCALING_ENVS:-32768,65536,16384}" --raw-steps 200 "${ours[@]}" 2>&1 | quiet
fi
if [[ $stages == *learning* ]]; then
  JAX_COMPILATION_CACHE_DIR=/tmp/mjxrl-jax-cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0 \
  python3 -m benchmarks.time_to_return --playground-config --num-envs 2048 --target 1e9 --max-steps 20000000 \
    --eval-every 5 --seeds "${SEEDS:-0,1,2}" --no-anchor "${ours[@]}" --out "$out/gpu_learning_20m.json" 2>&1 | quiet
fi
if [[ $stages == *first* ]]; then
  python3 -m benchmarks.first_update --out "$out/gpu_first_update.json" --variants "${VARIANTS:-cold,warm}" \
    "${ours[@]}" 2>&1 | quiet
fi
if [[ $stages == *profile* ]]; then
  for adv in ${PROFILE_ADVANTAGES:-batch minibatch}; do
    python3 -m benchmarks.gpu_profile --out "$out/gpu_profile_update_$adv.json" --trace-dir /tmp/mjxrl-traces \
      --cases update:scan "${ours[@]}" --set "advantages=$adv" 2>&1 | quiet
  done
fi
if [[ $stages == *fetchhand* ]]; then
  for env_id in FetchPush HandReach; do
    python3 -m benchmarks.train_throughput --env-id "$env_id" --no-anchor --out "$out/gpu_train_throughput_$env_id.json" \
      --ppo-envs 2048 --raw-envs 2048 --raw-steps 100 --ppo-chunks 2 "${PPO_SET_ARGS[@]}" 2>&1 | quiet
  done
fi
