#!/usr/bin/env bash
# Adversarial-exploration fig2 for one task on the GPU machine (issue 6), one device call:
#   bash benchmarks/prepare_gpu_carry.sh, then run with carry [".whl", ".whl_extra"] and
#   command: bash benchmarks/run_gpu_aae.sh FetchReach [more args for the experiment]
# Writes $OUT/fig2/TASK.json + .png (experiments/results layout) and $OUT/gpu_aae_TASK.json
# (wall time, samples/s over all methods and seeds).
set -euo pipefail
source benchmarks/device_env.sh
task=${1:?task}; shift
out=${OUT:-/tmp}
start=$(date +%s)
# run folders (checkpoints: large at 20 seeds) stay on the machine; results come back from $OUT
python3 -m experiments.adversarial_exploration fig2 --tasks "$task" --out "$out" --runs /tmp/aae_runs "$@"
python3 - "$task" "$out" "$start" <<'PY'
import json, sys, time, jax
task, out, start = sys.argv[1], sys.argv[2], float(sys.argv[3])
res = json.load(open(f"{out}/fig2/{task}.json"))
wall = time.time() - start
samples = sum(r["samples"][-1] * len(r["success_per_seed"]) for r in res["runs"].values())
row = {"task": task, "device": str(jax.devices()[0]), "wall_seconds": wall, "experiment_seconds": res["wall_seconds"],
       "collected_samples_all_methods_and_seeds": samples, "samples_per_s": samples / res["wall_seconds"],
       "per_method_seconds": {k: r["seconds"] for k, r in res["runs"].items()}, "command": res["command"]}
json.dump(row, open(f"{out}/gpu_aae_{task}.json", "w"), indent=1)
print(json.dumps(row, indent=1))
PY
