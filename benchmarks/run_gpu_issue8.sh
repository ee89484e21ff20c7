#!/usr/bin/env bash
# Issue 8 on the GPU machine, one device call: PPO at 2048 envs with TF32 learner matmuls vs the
# anchor at its own default precision, then time to the first update cold / with a warm cache.
#   bash benchmarks/prepare_gpu_carry.sh, then run with carry [".whl", ".whl_extra"] and
#   command: bash benchmarks/run_gpu_issue8.sh
set -euo pipefail
source benchmarks/device_env.sh
out=${OUT:-/tmp}
python3 -m benchmarks.train_throughput --out "$out/gpu_train_throughput_tf32.json" --ppo-envs 2048 --raw-envs "" \
  --ppo-chunks 2 --anchor-evals 3 --set matmul_precision=high 2>&1 | grep -v Warning
python3 -m benchmarks.first_update --out "$out/gpu_first_update.json" --variants cold,warm --set matmul_precision=high
