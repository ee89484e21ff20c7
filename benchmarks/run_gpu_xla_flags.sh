#!/usr/bin/env bash
# Issue 8, one device call: do XLA command buffers (CUDA graphs over fixed-trip-count loops) and a
# branch-free reset pool cut the launch-bound step and update? Each variant in its own process
# (XLA_FLAGS is read once per process). Rows: raw stepping on both sides under default flags and
# under command buffers; mjxrl PPO at 2048 envs: real resets (baseline), reset pool 4, reset pool 4
# with command buffers.
#   bash benchmarks/prepare_gpu_carry.sh, then run with carry [".whl", ".whl_extra"] and
#   command: bash benchmarks/run_gpu_xla_flags.sh
set -uo pipefail
source benchmarks/device_env.sh
out=${OUT:-/tmp}
cb=${CMDBUF_FLAGS:---xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL}
common=(--env-set ls_iterations=4)
ppo=(--no-anchor --raw-envs "" --ppo-envs 2048 --ppo-chunks 2 --set matmul_precision=high "${common[@]}")
run() {  # name, XLA_FLAGS, args...
  local name=$1 flags=$2; shift 2
  echo "== $name (XLA_FLAGS=$flags)"
  XLA_FLAGS=$flags python3 -m benchmarks.train_throughput --out "$out/gpu_xla_$name.json" "$@" 2>&1 \
    | grep --line-buffered -v Warning || echo "!! $name failed"
}
run raw_default "" --ppo-envs "" --raw-envs 2048 --raw-steps 200 "${common[@]}"
run raw_cmdbuf "$cb" --ppo-envs "" --raw-envs 2048 --raw-steps 200 "${common[@]}"
run ppo_pool_cmdbuf "$cb" "${ppo[@]}" --train-set reset_pool=4
run ppo_pool "" "${ppo[@]}" --train-set reset_pool=4
run ppo_base "" "${ppo[@]}"
