"""mjxrl environments; importing this package registers them."""

from mjxrl.envs import cheetah, fetch, jaco, point_mass, shadow_hand  # noqa: F401
