#!/usr/bin/env bash
# The GPU half of the benchmarks, as one device call (see ../shared/device/README.md):
#   bash benchmarks/prepare_gpu_carry.sh, then run with carry [".whl", ".whl_extra"] and
#   command: bash benchmarks/run_gpu.sh [args for train_throughput]
set -euo pipefail
source benchmarks/device_env.sh
python3 -m benchmarks.train_throughput --out "${OUT:-/tmp}/gpu_train_throughput.json" "$@"
