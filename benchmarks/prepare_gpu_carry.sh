#!/usr/bin/env bash
# Build what a GPU device call carries, inside the repository's ignored folders only:
#   .whl        wheels of what the GPU machine lacks (pip download, for the GPU machine's Python);
#   .whl_extra  the dm_control suite XMLs and Jaco model, gymnasium-robotics' Fetch and hand assets
#               (the dm_control wheel alone does not fit the carry's 64 MiB).
# Call it from the repository root with the project's venv active: bash benchmarks/prepare_gpu_carry.sh
# then run a suite with carry [".whl", ".whl_extra"] and command: bash benchmarks/device.sh SUITE
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
mkdir -p .whl
# what the GPU machine's base image (CPython 3.12) lacks, pinned as pyproject pins them (the carry must match);
# playground and mediapy are the bench extra's (playground does not import mediapy)
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --platform manylinux_2_28_x86_64 -d .whl \
  mujoco==4.0.1 mujoco-core==4.0.1 mujoco-studio==4.0.1 mujoco-mjx==3.17.0 brax==0.14.2 jaxopt==0.8.5 \
  ml-collections==1.1.0 tensorboardx==2.6.5 trimesh==5.2.5 glfw==2.11.1 pyopengl==4.0.0 playground==0.2.0 \
  mediapy==1.2.7 lxml==6.2.1
rm -f .whl/mjxrl-*.whl .whl/*.tar.gz
src=$(python3 -c "import importlib.util as u; print(list(u.find_spec('dm_control').submodule_search_locations)[0])")
rm -rf .whl_extra && mkdir -p .whl_extra/dm_control/suite && touch .whl_extra/dm_control/__init__.py
cp "$src"/suite/*.xml .whl_extra/dm_control/suite/ && cp -r "$src"/suite/common .whl_extra/dm_control/suite/
rm -rf .whl_extra/dm_control/suite/common/__pycache__ .whl_extra/dm_control/suite/common/*.py
# the Kinova Jaco model (envs/jaco.py reads dm_control's third_party/kinova folder)
mkdir -p .whl_extra/dm_control/third_party && cp -r "$src"/third_party/kinova .whl_extra/dm_control/third_party/
# the Fetch and Shadow-hand assets of gymnasium-robotics (envs/fetch.py and envs/shadow_hand.py only read its asset folders)
gr=$(python3 -c "import importlib.util as u; print(list(u.find_spec('gymnasium_robotics').submodule_search_locations)[0])")
mkdir -p .whl_extra/gymnasium_robotics/envs/assets/stls && touch .whl_extra/gymnasium_robotics/__init__.py
cp -r "$gr"/envs/assets/fetch "$gr"/envs/assets/hand "$gr"/envs/assets/textures .whl_extra/gymnasium_robotics/envs/assets/
cp -r "$gr"/envs/assets/stls/fetch "$gr"/envs/assets/stls/hand .whl_extra/gymnasium_robotics/envs/assets/stls/
du -sh .whl .whl_extra
