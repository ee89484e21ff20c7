#!/usr/bin/env bash
# Kept for calls that expect its $OUT/gpu_*.json file names; the same run as a suite: bash benchmarks/device.sh gpu-pixel-envs
# The latent-DDPG paper's pixel envs on the GPU machine, one device call: CheetahRunPixels and
# PegInsertion with MJX-JAX physics and the JAX ray caster (pixels) beside the same envs without
# frames (physics), at 1024 and 4096 envs (benchmarks/pixel_env_throughput.py). No bare-MuJoCo side
# here (no OpenGL on the machine); the CPU rows carry it.
#   bash benchmarks/prepare_gpu_carry.sh, then run with carry [".whl", ".whl_extra"] and
#   command: bash benchmarks/run_gpu_pixel_envs.sh [args for pixel_env_throughput]
# Targets: CheetahRunPixels >= 500K env steps/s with
# rendering at 4096 envs, PegInsertion >= 50K.
set -euo pipefail
source benchmarks/device_env.sh
if [ ! -f .whl_extra/dm_control/third_party/kinova/jaco_arm.xml ]; then
  echo "no .whl_extra/dm_control/third_party/kinova: rebuild the carry with benchmarks/prepare_gpu_carry.sh" >&2
  exit 2
fi
export MJXRL_CACHE=/tmp/mjxrl_cache
timeout 560 python3 -m benchmarks.pixel_env_throughput --impl jax --envs 1024,4096 --step-budget 40960 --rounds 2 \
  --no-reference --no-returns --out "${OUT:-/tmp}/gpu_pixel_env_throughput.json" "$@" 2>&1 | grep -v Warning
