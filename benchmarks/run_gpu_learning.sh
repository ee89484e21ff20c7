#!/usr/bin/env bash
# Issue 8's learning check on the GPU machine, one device call: mjxrl PPO with Playground's
# CheetahRun config (TF32 learner matmuls) for 20M env steps, 3 seeds, evaluation at the end.
#   command: bash benchmarks/run_gpu_learning.sh   (carry [".whl", ".whl_extra"])
set -euo pipefail
source benchmarks/device_env.sh
export JAX_COMPILATION_CACHE_DIR=/tmp/mjxrl-jax-cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0
python3 -m benchmarks.time_to_return --playground-config --num-envs 2048 --target 1e9 --max-steps 20000000 \
  --eval-every 5 --seeds "${SEEDS:-0,1,2}" --no-anchor --set matmul_precision=high \
  --out "${OUT:-/tmp}/gpu_learning_20m.json" 2>&1 | grep -v Warning
