#!/usr/bin/env bash
# Issue 8 on the GPU machine, one device call, in stages (STAGES, default all three):
#   train:    PPO at 2048 envs (TF32 learner matmuls, 4 line-search iterations: on MJX the same
#             trajectories as Playground's 8, see envs/cheetah.py; mjxrl's defaults otherwise) vs the anchor at
#             its own default precision, then raw stepping at 2048..32768 envs on both sides;
#   learning: mjxrl PPO with Playground's config for 20M env steps over 3 seeds (run_gpu_learning.sh);
#   first:    time to the first update, cold / with a warm persistent cache (VARIANTS).
#   bash benchmarks/prepare_gpu_carry.sh, then run with carry [".whl", ".whl_extra"] and
#   command: bash benchmarks/run_gpu_issue8.sh
set -euo pipefail
source benchmarks/device_env.sh
out=${OUT:-/tmp}
stages=${STAGES:-train,learning,first}
if [[ $stages == *train* ]]; then
  python3 -m benchmarks.train_throughput --out "$out/gpu_train_throughput.json" --ppo-envs 2048 \
    --raw-envs "${RAW_ENVS:-2048,8192,32768}" --raw-steps 200 --ppo-chunks 3 --anchor-evals 3 \
    --set matmul_precision=high --env-set ls_iterations=4 2>&1 | grep --line-buffered -v Warning
fi
if [[ $stages == *learning* ]]; then
  JAX_COMPILATION_CACHE_DIR=/tmp/mjxrl-jax-cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0 \
  python3 -m benchmarks.time_to_return --playground-config --num-envs 2048 --target 1e9 --max-steps 20000000 \
    --eval-every 5 --seeds "${SEEDS:-0,1,2}" --no-anchor --set matmul_precision=high --env-set ls_iterations=4 \
    --out "$out/gpu_learning_20m.json" 2>&1 | grep --line-buffered -v Warning
fi
if [[ $stages == *first* ]]; then
  python3 -m benchmarks.first_update --out "$out/gpu_first_update.json" --variants "${VARIANTS:-cold,warm}" \
    --set matmul_precision=high --env-set ls_iterations=4 2>&1 | grep --line-buffered -v Warning
fi
