"""mjxrl environments; importing this package registers them."""

from mjxrl.envs import cheetah, fetch, jaco, peg_insertion, point_mass, shadow_hand  # noqa: F401
