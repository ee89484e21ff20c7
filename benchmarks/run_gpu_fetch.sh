#!/usr/bin/env bash
# Fetch and HandReach on the GPU machine: MJX-JAX raw-step rows with the native CPU reference, one device call:
#   bash benchmarks/prepare_gpu_carry.sh, then run with carry [".whl", ".whl_extra"] and
#   command: bash benchmarks/run_gpu_fetch.sh [args for mjx_throughput]
set -euo pipefail
source benchmarks/device_env.sh
python3 -m benchmarks.mjx_throughput --out "${OUT:-/tmp}/gpu_fetch_mjx_throughput.json" "$@"
