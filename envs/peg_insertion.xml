<!-- PegInsertion's task objects (mjxrl's own model): a capsule peg that hangs on a string
     from the arm's hand, and a square tube of four boxes on the table. envs/peg_insertion.py
     attaches both to dm_control's Jaco and adds the string (a tendon or a capsule chain),
     which must reference the robot. Sizes are those of envs/peg_insertion.py's constants:
     peg radius 12 mm, cylinder half-length 40 mm; tube opening 40 mm square, 80 mm tall. -->
<mujoco model="peg_insertion_objects">
  <default>
    <default class="wall">
      <geom type="box" size="0.005 0.025 0.04" rgba="0.9 0.9 0.9 1" friction="0.5 0.005 0.0001" condim="3"/>
    </default>
  </default>
  <worldbody>
    <body name="tube" pos="0 0 0">
      <geom name="tube_wall_px" class="wall" pos="0.025 0 0.04"/>
      <geom name="tube_wall_nx" class="wall" pos="-0.025 0 0.04"/>
      <geom name="tube_wall_py" class="wall" pos="0 0.025 0.04" euler="0 0 90"/>
      <geom name="tube_wall_ny" class="wall" pos="0 -0.025 0.04" euler="0 0 90"/>
      <site name="tube_top" pos="0 0 0.08" size="0.005" rgba="0 1 0 0" group="4"/>
    </body>
    <body name="peg" pos="0 0 0.3">
      <freejoint name="peg"/>
      <geom name="peg" type="capsule" size="0.012 0.04" mass="0.02" rgba="0.15 0.35 0.9 1"
            friction="0.5 0.005 0.0001" condim="3"/>
      <site name="peg_top" pos="0 0 0.052" size="0.004" rgba="1 1 0 0" group="4"/>
      <site name="peg_tip" pos="0 0 -0.052" size="0.004" rgba="1 0 0 0" group="4"/>
    </body>
  </worldbody>
</mujoco>
