#!/usr/bin/env bash
# Render throughput on the GPU machine (issue 7), one device call:
#   bash benchmarks/prepare_gpu_carry.sh, then run with carry [".whl", ".whl_extra"] and
#   command: bash benchmarks/run_gpu_render.sh [args for render_throughput]
# MuJoCo's renderer is tried through the NVIDIA driver's EGL; without it the rows say why.
set -euo pipefail
source benchmarks/device_env.sh
python3 -m benchmarks.render_throughput --out "${OUT:-/tmp}/gpu_render_throughput.json" --grid "${OUT:-/tmp}/gpu_render_grid.png" "$@"
