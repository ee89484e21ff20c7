#!/usr/bin/env bash
# The native backend on the GPU machine's CPU cores (JAX on the CPU), as one device call:
#   run with carry [".whl", ".whl_extra"], command: bash benchmarks/run_host_cpu.sh
set -euo pipefail
source benchmarks/device_env.sh
export JAX_PLATFORMS=cpu
timeout "${RAW_S:-300}" python3 -m benchmarks.native_throughput --out "${OUT:-/tmp}/host_cpu_native_throughput.json" || true
timeout "${PPO_S:-260}" python3 -m benchmarks.train_throughput --impl native --raw-envs "" --ppo-envs "${PPO_ENVS:-1024}" \
  --out "${OUT:-/tmp}/host_cpu_native_train_throughput.json" || true
