#!/usr/bin/env bash
# One device call runs one suite on the GPU machine (python -m benchmarks --list shows them):
#   bash benchmarks/prepare_gpu_carry.sh                      (here, once: builds .whl and .whl_extra)
#   run with carry [".whl", ".whl_extra"] and command: bash benchmarks/device.sh SUITE [runner args]
# Results are written under /tmp/mjxrl-results/<device-tag>/ (benchmarks) and .../<device-tag>/<experiment>/
# (experiments), and packed into $OUT/results.tgz when the call ends, even when a step failed or timed out:
# a device call brings back files at most two folders below $OUT, and an experiment's results sit deeper.
# Here: tar -xzf <files_at>/results.tgz -C benchmarks/results (benchmarks) or experiments/results (experiments).
set -euo pipefail
source benchmarks/device_env.sh
export MJXRL_CACHE=${MJXRL_CACHE:-/tmp/mjxrl_cache}
results=${MJXRL_DEVICE_RESULTS:-/tmp/mjxrl-results}
mkdir -p "$results"
pack() { [ -n "${OUT:-}" ] && tar -czf "$OUT/results.tgz" -C "$results" . && tar -tzf "$OUT/results.tgz"; }
trap pack EXIT
python3 -m benchmarks "$@" --results "$results"
