#!/usr/bin/env bash
# Kept for calls that expect its $OUT/gpu_*.json file names; the same run as a suite: bash benchmarks/device.sh gpu-gail
# Reinforcement + imitation training rates on the GPU machine, one device call: PPO on state (the
# reference), PPO + GAIL on state, the visuomotor GAIL learner on 64x64 pixels, and the pixel env's
# random-action floor, all on JacoLift in MJX-JAX at 1024 envs (benchmarks/gail_throughput.py).
#   bash benchmarks/prepare_gpu_carry.sh, then run with carry [".whl", ".whl_extra"] and
#   command: bash benchmarks/run_gpu_gail.sh [args for gail_throughput]
set -euo pipefail
source benchmarks/device_env.sh
if [ ! -f .whl_extra/dm_control/third_party/kinova/jaco_arm.xml ]; then
  echo "no .whl_extra/dm_control/third_party/kinova: rebuild the carry with benchmarks/prepare_gpu_carry.sh" >&2
  exit 2
fi
export MJXRL_CACHE=/tmp/mjxrl_cache
timeout 560 python3 -m benchmarks.gail_throughput --mode gpu --out "${OUT:-/tmp}/gpu_gail_throughput.json" "$@" 2>&1 | grep -v Warning
