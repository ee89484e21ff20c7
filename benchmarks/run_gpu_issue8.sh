#!/usr/bin/env bash
# Issue 8 on the GPU machine, one device call: PPO at 2048 envs (TF32 learner matmuls, mjxrl's
# defaults otherwise) vs the anchor at its own default precision, raw stepping at 2048..32768
# envs on both sides, then time to the first update cold / with a warm persistent cache.
#   bash benchmarks/prepare_gpu_carry.sh, then run with carry [".whl", ".whl_extra"] and
#   command: bash benchmarks/run_gpu_issue8.sh      (learning: benchmarks/run_gpu_learning.sh)
set -euo pipefail
source benchmarks/device_env.sh
out=${OUT:-/tmp}
python3 -m benchmarks.train_throughput --out "$out/gpu_train_throughput.json" --ppo-envs 2048 \
  --raw-envs "${RAW_ENVS:-2048,8192,32768}" --raw-steps 200 --ppo-chunks 3 --anchor-evals 3 \
  --set matmul_precision=high 2>&1 | grep -v Warning
python3 -m benchmarks.first_update --out "$out/gpu_first_update.json" --variants "${VARIANTS:-cold,warm}" \
  --set matmul_precision=high 2>&1 | grep -v Warning
