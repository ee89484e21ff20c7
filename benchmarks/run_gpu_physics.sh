#!/usr/bin/env bash
# Issue 8, where the time goes on the device (one call): profiles of raw stepping with each
# solver loop and of one PPO iteration, then the solver-settings sweep at 2048 envs.
#   bash benchmarks/prepare_gpu_carry.sh, then run with carry [".whl", ".whl_extra"] and
#   command: bash benchmarks/run_gpu_physics.sh
set -euo pipefail
source benchmarks/device_env.sh
out=${OUT:-/tmp}
python3 -m benchmarks.gpu_profile --out "$out/gpu_profile.json" --trace-dir /tmp/mjxrl-traces \
  --cases "${CASES:-raw:while,raw:scan,raw:unrolled,ppo:scan}" --set matmul_precision=high 2>&1 | grep -v Warning
python3 -m benchmarks.solver_settings --env-id CheetahRun --envs 2048 --steps 200 \
  --settings "${SETTINGS:-4/8,4/8:scan,4/4:scan,2/8:scan,1/8}" --out "$out/gpu_cheetah_solver.json" 2>&1 | grep -v Warning
