"""Reference oracle for the gymnasium-robotics parity tests (``tests/test_fetch_oracle.py``,
``tests/test_hand_oracle.py``; client in ``tests/oracle_client.py``).

Runs gymnasium-robotics' Fetch v4 and HandReach v3 envs (the reference implementation) in a separate
Python that has ``mujoco`` and ``gymnasium-robotics`` but not mjxrl or JAX, so the
reference keeps its own MuJoCo version. Standalone: imports only numpy, gymnasium,
gymnasium_robotics and mujoco.

Protocol (stdin/stdout, binary): every message, both ways, is an 8-byte little-endian
length followed by that many bytes of an ``.npz`` archive (``np.savez``; strings are
0-d unicode arrays, nothing is pickled). Requests carry ``cmd``:

* ``reset``: ``env_id`` (e.g. ``FetchPush-v4``, ``HandReach-v3``), ``num_envs`` K, ``seed`` base. Takes
  K envs (the set later ``step``s advance; made on first use and kept for reuse, which
  is exact: a reset with a seed does not depend on the env's past) and resets env i
  with seed ``base + i``. Reply, stacked over envs: ``qpos`` (K, nq), ``qvel`` (K, nv)
  (``data.qpos``/``data.qvel``, the reference's full state, base slides included),
  ``goal``, ``observation``, ``achieved_goal``, ``desired_goal``, ``time``, the task's
  sampling anchors (Fetch: ``initial_gripper_xpos``, ``height_offset``, 0 without an
  object; HandReach: ``initial_goal``, ``palm_xpos``); and the model's ``joint_names``,
  ``jnt_qposadr``, ``jnt_dofadr``.
* ``sample``: as ``reset`` but on one spare env reset K times (fast for start-state
  statistics); leaves the set of ``reset`` untouched.
* ``step``: ``action`` (K, action size). Steps every env once (the unwrapped env: no
  time limit, so any number of steps works). Reply: ``observation``, ``achieved_goal``,
  ``desired_goal``, ``reward``, ``is_success`` (float), ``qpos``, ``qvel``, ``ncon``
  (contacts after the step).
* ``replay``: ``actions`` (K, T, action size). T steps of ``step`` in one round trip; reply as
  ``step`` with a time axis after the env axis (K, T, ...).
* ``close``: reply ``ok`` and exit. End of input also exits.

Errors are replied as ``{"error": message}`` and the loop continues.

Usage: ``python tests/oracle_robotics.py`` (then speak the protocol), or
``python tests/oracle_robotics.py --selftest`` to check the installation.
"""

from __future__ import annotations

import io
import os
import struct
import sys
import traceback

# The protocol owns the original stdout; anything else printed (gymnasium-robotics'
# import banner, MuJoCo warnings from C) goes to stderr.
_PROTO_OUT = os.fdopen(os.dup(1), "wb", buffering=0)
os.dup2(2, 1)
sys.stdout = sys.stderr

import numpy as np  # noqa: E402


def read_message(stream) -> dict | None:
    header = stream.read(8)
    if len(header) < 8:
        return None
    (n,) = struct.unpack("<Q", header)
    payload = stream.read(n)
    with np.load(io.BytesIO(payload), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def write_message(stream, arrays: dict) -> None:
    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    data = buf.getvalue()
    stream.write(struct.pack("<Q", len(data)) + data)
    stream.flush()


class Oracle:
    def __init__(self):
        import gymnasium as gym
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
        self._gym = gym
        self.envs: list = []
        self.pools: dict[tuple[str, str], list] = {}

    def _make(self, env_id: str, count: int, tag: str = "") -> list:
        pool = self.pools.setdefault((env_id, tag), [])
        while len(pool) < count:
            pool.append(self._gym.make(env_id).unwrapped)
        return pool[:count]

    @staticmethod
    def _anchors(env) -> dict:
        """The task's goal-sampling anchors (Fetch or HandReach)."""
        if hasattr(env, "initial_gripper_xpos"):
            return {"initial_gripper_xpos": np.asarray(env.initial_gripper_xpos, np.float64).copy(),
                    "height_offset": float(env.height_offset) if env.has_object else 0.0}
        return {"initial_goal": np.asarray(env.initial_goal, np.float64).copy(),
                "palm_xpos": np.asarray(env.palm_xpos, np.float64).copy()}

    def _reset_one(self, env, seed: int, out: dict) -> None:
        obs, _ = env.reset(seed=seed)
        fields = {"qpos": env.data.qpos.copy(), "qvel": env.data.qvel.copy(),
                  "goal": np.asarray(env.goal, np.float64).copy(), "time": float(env.data.time),
                  **self._anchors(env), **{k: obs[k] for k in ("observation", "achieved_goal", "desired_goal")}}
        for k, v in fields.items():
            out.setdefault(k, []).append(v)

    def reset(self, env_id: str, num_envs: int, seed: int, sample: bool = False) -> dict:
        out: dict[str, list] = {}
        if sample:
            (env,) = self._make(env_id, 1, "sample")
            for i in range(num_envs):
                self._reset_one(env, seed + i, out)
        else:
            self.envs = self._make(env_id, num_envs)
            for i, env in enumerate(self.envs):
                self._reset_one(env, seed + i, out)
        reply = {k: np.stack([np.asarray(v) for v in vals]) for k, vals in out.items()}
        m = env.model
        reply["joint_names"] = np.array([m.joint(j).name for j in range(m.njnt)])
        reply["jnt_qposadr"] = np.asarray(m.jnt_qposadr)
        reply["jnt_dofadr"] = np.asarray(m.jnt_dofadr)
        return reply

    def step(self, action: np.ndarray) -> dict:
        action = np.asarray(action, np.float64)
        size = self.envs[0].action_space.shape[0] if self.envs else 0
        if action.shape != (len(self.envs), size):
            raise ValueError(f"action shape {action.shape}, expected ({len(self.envs)}, {size})")
        out: dict[str, list] = {k: [] for k in (
            "observation", "achieved_goal", "desired_goal", "reward", "is_success", "qpos", "qvel", "ncon")}
        for env, a in zip(self.envs, action):
            obs, reward, _, _, info = env.step(a)
            for k in ("observation", "achieved_goal", "desired_goal"):
                out[k].append(obs[k])
            out["reward"].append(float(reward))
            out["is_success"].append(float(info["is_success"]))
            out["qpos"].append(env.data.qpos.copy())
            out["qvel"].append(env.data.qvel.copy())
            out["ncon"].append(int(env.data.ncon))
        return {k: np.stack([np.asarray(v) for v in vals]) for k, vals in out.items()}

    def replay(self, actions: np.ndarray) -> dict:
        steps = [self.step(actions[:, t]) for t in range(actions.shape[1])]
        return {k: np.stack([s[k] for s in steps], axis=1) for k in steps[0]}


def serve(inp, out) -> None:
    oracle = Oracle()
    while True:
        msg = read_message(inp)
        if msg is None:
            return
        try:
            cmd = str(msg["cmd"])
            if cmd == "reset":
                reply = oracle.reset(str(msg["env_id"]), int(msg["num_envs"]), int(msg["seed"]))
            elif cmd == "sample":
                reply = oracle.reset(str(msg["env_id"]), int(msg["num_envs"]), int(msg["seed"]), sample=True)
            elif cmd == "step":
                reply = oracle.step(msg["action"])
            elif cmd == "replay":
                reply = oracle.replay(msg["actions"])
            elif cmd == "close":
                write_message(out, {"ok": np.array(True)})
                return
            else:
                raise ValueError(f"unknown cmd {cmd!r}")
        except Exception:  # report and keep serving
            reply = {"error": np.array(traceback.format_exc())}
        write_message(out, reply)


def selftest() -> None:
    import mujoco
    import gymnasium_robotics

    oracle = Oracle()
    r = oracle.reset("FetchPush-v4", 2, 0)
    s = oracle.step(np.zeros((2, 4)))
    oracle.reset("HandReach-v3", 1, 0)
    oracle.step(np.zeros((1, 20)))
    print(f"mujoco {mujoco.__version__}, gymnasium-robotics {gymnasium_robotics.__version__}: "
          f"qpos {r['qpos'].shape}, observation {s['observation'].shape}", file=sys.stderr)
    write_message(_PROTO_OUT, {"mujoco": np.array(mujoco.__version__),
                               "gymnasium_robotics": np.array(gymnasium_robotics.__version__)})


if __name__ == "__main__":
    if "--selftest" in sys.argv[1:]:
        selftest()
    else:
        serve(sys.stdin.buffer, _PROTO_OUT)
