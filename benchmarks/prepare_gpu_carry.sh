#!/usr/bin/env bash
# Build what a GPU device call carries: wheels of what the GPU machine lacks (.whl) and the
# dm_control suite XMLs (.whl_extra; the 56 MB dm_control wheel does not fit the 64 MiB carry).
set -euo pipefail
../shared/device/fetch-wheels mujoco mujoco-core mujoco-studio glfw pyopengl mujoco-mjx brax jaxopt ml-collections \
  tensorboardx trimesh playground==0.2.0 mediapy==1.2.7 lxml  # not in the base venv, so pinned: playground as the bench extra, mediapy (playground does not import it)
src=$(python3 -c "import importlib.util as u; print(list(u.find_spec('dm_control').submodule_search_locations)[0])")
rm -f .whl/mjxrl-*.whl; rm -rf .whl_extra && mkdir -p .whl_extra/dm_control/suite && touch .whl_extra/dm_control/__init__.py
cp "$src"/suite/*.xml .whl_extra/dm_control/suite/ && cp -r "$src"/suite/common .whl_extra/dm_control/suite/
rm -f .whl/mjxrl-*.whl; rm -rf .whl_extra/dm_control/suite/common/__pycache__ .whl_extra/dm_control/suite/common/*.py
# the Kinova Jaco model (envs/jaco.py reads dm_control's third_party/kinova folder)
mkdir -p .whl_extra/dm_control/third_party && cp -r "$src"/third_party/kinova .whl_extra/dm_control/third_party/
# the Fetch and Shadow-hand assets of gymnasium-robotics (envs/fetch.py and envs/shadow_hand.py only read its asset folders)
gr=$(python3 -c "import importlib.util as u; print(list(u.find_spec('gymnasium_robotics').submodule_search_locations)[0])")
mkdir -p .whl_extra/gymnasium_robotics/envs/assets/stls && touch .whl_extra/gymnasium_robotics/__init__.py
cp -r "$gr"/envs/assets/fetch "$gr"/envs/assets/hand "$gr"/envs/assets/textures .whl_extra/gymnasium_robotics/envs/assets/
cp -r "$gr"/envs/assets/stls/fetch "$gr"/envs/assets/stls/hand .whl_extra/gymnasium_robotics/envs/assets/stls/
grep -qx "/.whl_extra/" .git/info/exclude || echo "/.whl_extra/" >> .git/info/exclude
du -sh .whl .whl_extra
