#!/usr/bin/env bash
# Kept for calls that expect its $OUT/gpu_*.json file names; the same run as a suite: bash benchmarks/device.sh gpu-ddpg
# Latent DDPG on the GPU machine, one device call: DDPG update rates and trajectory-optimisation
# action latency for batches of envs (benchmarks/ddpg_throughput.py), then the state-DDPG sanity
# run on CheetahRun (experiments/latent_ddpg.py state: 500K env steps per seed, 5 seeds vmapped;
# target eval return >= 600), capped so the call returns within 600 s.
#   bash benchmarks/prepare_gpu_carry.sh, then run with carry [".whl", ".whl_extra"] and
#   command: bash benchmarks/run_gpu_ddpg.sh
set -euo pipefail
source benchmarks/device_env.sh
export MJXRL_CACHE=/tmp/mjxrl_cache
out="${OUT:-/tmp}"
timeout 170 python3 -m benchmarks.ddpg_throughput --envs 25,256,1024 --horizons 1,10 --linesearch-steps 8 \
  --plan-batches 0 --out "$out/gpu_ddpg_throughput.json" 2>&1 | grep -v Warning || echo "ddpg_throughput: stopped (rc $?)"
# the run's folder comes back under $OUT (metrics.csv, curves); checkpoints stay behind
timeout 380 python3 -m experiments.latent_ddpg state --seeds 5 --out "$out/latent_ddpg" --runs /tmp/latent_ddpg_runs \
  2>&1 | grep -v Warning || echo "latent_ddpg state: stopped (rc $?)"
mkdir -p "$out/latent_ddpg/state/runs" && cp /tmp/latent_ddpg_runs/*/metrics.csv "$out/latent_ddpg/state/runs/" 2>/dev/null || true
