"""Run a test module's function in a fresh CPU process with XLA's fusion emitters off.

MJX-JAX on XLA:CPU needs :data:`mjxrl.physics.CPU_XLA_FLAG` for deep kinematic chains (the
Jaco arm, the peg's string): with the emitters on, one forward pass can take tens of seconds.
XLA reads the flag once per process, so a test's MJX-JAX side runs in a child process.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys
from typing import Any

from mjxrl import physics

_HERE = pathlib.Path(__file__).resolve().parent


def call(module: str, function: str, *args: Any, timeout: float = 900) -> Any:
    """``tests/<module>.py``'s ``function(*args)`` in a flagged child process; the
    arguments and the result travel as JSON (lists for arrays)."""
    code = (f"import sys, json; sys.path.insert(0, {str(_HERE)!r}); from {module} import {function} as f; "
            "print(json.dumps(f(*json.loads(sys.stdin.read()))))")
    env = {**os.environ, "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} {physics.CPU_XLA_FLAG}".strip(),
           "JAX_PLATFORMS": "cpu"}
    out = subprocess.run([sys.executable, "-c", code], input=json.dumps(args), env=env, capture_output=True, text=True,
                         timeout=timeout)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])
