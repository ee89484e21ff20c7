#!/usr/bin/env bash
# One device call runs one suite on the GPU machine (python -m benchmarks --list shows them):
#   bash benchmarks/prepare_gpu_carry.sh                      (here, once: builds .whl and .whl_extra)
#   run with carry [".whl", ".whl_extra"] and command: bash benchmarks/device.sh SUITE [runner args]
# Results come back under $OUT/<device-tag>/ (benchmarks) and $OUT/<device-tag>/<experiment>/ (experiments);
# copy them into benchmarks/results/ and experiments/results/.
set -euo pipefail
source benchmarks/device_env.sh
export MJXRL_CACHE=${MJXRL_CACHE:-/tmp/mjxrl_cache}
exec python3 -m benchmarks "$@" --results "${OUT:-/tmp/mjxrl-bench}"
