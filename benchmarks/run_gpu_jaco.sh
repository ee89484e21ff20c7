#!/usr/bin/env bash
# Kept for calls that expect its $OUT/gpu_*.json file names; the same run as a suite: bash benchmarks/device.sh gpu-jaco
# Jaco tasks on the GPU machine, one device call: MJX-JAX state only at 4096 envs against native
# MuJoCo on the machine's CPU cores, then JacoLift pixels (every step and every 4th step, with
# physics only beside them); compile times in the rows (benchmarks/jaco_throughput.py).
#   bash benchmarks/prepare_gpu_carry.sh (it copies the Jaco model too), then run with carry [".whl", ".whl_extra"] and command: bash benchmarks/run_gpu_jaco.sh [args for jaco_throughput]
set -euo pipefail
source benchmarks/device_env.sh
if [ ! -f .whl_extra/dm_control/third_party/kinova/jaco_arm.xml ]; then
  echo "no .whl_extra/dm_control/third_party/kinova: rebuild the carry with benchmarks/prepare_gpu_carry.sh" >&2
  exit 2
fi
timeout 560 python3 -m benchmarks.jaco_throughput --mode gpu --out "${OUT:-/tmp}/gpu_jaco_throughput.json" "$@" 2>&1 | grep -v Warning
