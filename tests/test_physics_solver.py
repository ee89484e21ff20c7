"""The fixed-trip-count constraint solve (``physics.solve``) against ``mjx.solve``.

A small scene with contacts, friction and a joint limit, so that every solver stage runs
and simulations converge after different numbers of iterations; ``scan`` must give the
same trajectories as MJX's early-exit ``while`` loop (the same iterations and stop rule).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjxrl import physics

SCENE = """
<mujoco>
  <option timestep="0.01" iterations="6" ls_iterations="4"/>
  <worldbody>
    <geom type="plane" size="2 2 0.1"/>
    <body pos="0.3 0 0.5"><freejoint/><geom type="sphere" size="0.08"/></body>
    <body pos="-0.3 0 0.4">
      <joint type="hinge" axis="0 1 0" range="-0.5 0.5" limited="true"/>
      <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.04"/>
    </body>
  </worldbody>
</mujoco>
"""


def _trajectory(loop: str, steps: int = 40) -> np.ndarray:
    phys = physics.load(mujoco.MjModel.from_xml_string(SCENE), impl="jax", solver_loop=loop)
    nq, nv = phys.mj_model.nq, phys.mj_model.nv
    qpos0 = jnp.asarray(phys.mj_model.qpos0)
    # different drops per simulation: they converge after different numbers of iterations
    qvel = 2.0 * jax.random.normal(jax.random.PRNGKey(0), (6, nv))

    @jax.jit
    def run(qvel):
        def one(v):
            data = physics.reset_data(phys, qpos0, v)
            step = lambda d, _: (physics.step(phys, d, jnp.zeros(0)),) * 2  # noqa: E731
            return jax.lax.scan(step, data, None, length=steps)[1].qpos

        return jax.vmap(one)(qvel)

    out = np.asarray(run(qvel))
    assert out.shape == (6, steps, nq)
    return out


@pytest.mark.slow  # CI covers the default (scan) solver through tests/test_native.py's MJX-vs-native agreement
def test_scan_solver_equals_mjx_while_loop():
    ref = _trajectory("while")
    assert np.ptp(ref[:, :, 2]) > 0.05, "the bodies must fall and hit the floor, or the check is vacuous"
    np.testing.assert_allclose(_trajectory("scan"), ref, atol=1e-5)


def test_unknown_solver_loop_names_the_valid_ones():
    with pytest.raises(ValueError, match="valid: while, scan, unrolled"):
        physics.load(mujoco.MjModel.from_xml_string(SCENE), impl="jax", solver_loop="fori")
