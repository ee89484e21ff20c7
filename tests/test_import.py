"""Importing mjxrl (and building an env) leaves the process as it was: no global JAX settings, no
XLA flags, no import-path patching. Learners and programs set their matmul precision where they
need it."""

from __future__ import annotations

import json
import subprocess
import sys

PROBE = """
import json, os, sys
import jax
before = (jax.config.jax_default_matmul_precision, os.environ.get("XLA_FLAGS"), list(sys.path))
import mjxrl, mjxrl.envs, mjxrl.loops, mjxrl.render
mjxrl.make("PointMassEasy", impl="native")
after = (jax.config.jax_default_matmul_precision, os.environ.get("XLA_FLAGS"), list(sys.path))
print(json.dumps({"same": before == after, "before": before, "after": after,
                  "envs_path": list(mjxrl.envs.__path__)}))
"""


def test_import_has_no_global_side_effects():
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["same"], f"importing mjxrl changed the process: {res['before']} -> {res['after']}"
    assert len(res["envs_path"]) == 1 and res["envs_path"][0].rstrip("/").endswith("envs")
