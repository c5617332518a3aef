<mujoco model="cup">
  <!-- An opaque cup standing upside down, its origin at the rim's centre on the table. MuJoCo collides every
       geom as a convex shape, so the hollow body is a ring of 12 overlapping wall boxes (no gap to see through)
       closed by a top disc; a square knob on top is what the right gripper grasps from above.
       Outer radius 3.5 cm, inner 3.0 cm, 8 cm tall to the disc, knob 2.4 cm wide and 3 cm tall. -->
  <worldbody>
    <body>
      <body name="object">
        <geom name="wall0" type="box" size="0.0025 0.0099 0.038" pos="0.0325 0.0000 0.038" quat="1.000000 0 0 0.000000"
              group="0" density="1200" friction="1 0.005 0.0001" rgba="0.55 0.6 0.7 1"/>
        <geom name="wall1" type="box" size="0.0025 0.0099 0.038" pos="0.0281 0.0162 0.038" quat="0.965926 0 0 0.258819"
              group="0" density="1200" friction="1 0.005 0.0001" rgba="0.55 0.6 0.7 1"/>
        <geom name="wall2" type="box" size="0.0025 0.0099 0.038" pos="0.0163 0.0281 0.038" quat="0.866025 0 0 0.500000"
              group="0" density="1200" friction="1 0.005 0.0001" rgba="0.55 0.6 0.7 1"/>
        <geom name="wall3" type="box" size="0.0025 0.0099 0.038" pos="0.0000 0.0325 0.038" quat="0.707107 0 0 0.707107"
              group="0" density="1200" friction="1 0.005 0.0001" rgba="0.55 0.6 0.7 1"/>
        <geom name="wall4" type="box" size="0.0025 0.0099 0.038" pos="-0.0162 0.0281 0.038" quat="0.500000 0 0 0.866025"
              group="0" density="1200" friction="1 0.005 0.0001" rgba="0.55 0.6 0.7 1"/>
        <geom name="wall5" type="box" size="0.0025 0.0099 0.038" pos="-0.0281 0.0162 0.038" quat="0.258819 0 0 0.965926"
              group="0" density="1200" friction="1 0.005 0.0001" rgba="0.55 0.6 0.7 1"/>
        <geom name="wall6" type="box" size="0.0025 0.0099 0.038" pos="-0.0325 0.0000 0.038" quat="0.000000 0 0 1.000000"
              group="0" density="1200" friction="1 0.005 0.0001" rgba="0.55 0.6 0.7 1"/>
        <geom name="wall7" type="box" size="0.0025 0.0099 0.038" pos="-0.0281 -0.0162 0.038" quat="-0.258819 0 0 0.965926"
              group="0" density="1200" friction="1 0.005 0.0001" rgba="0.55 0.6 0.7 1"/>
        <geom name="wall8" type="box" size="0.0025 0.0099 0.038" pos="-0.0163 -0.0281 0.038" quat="-0.500000 0 0 0.866025"
              group="0" density="1200" friction="1 0.005 0.0001" rgba="0.55 0.6 0.7 1"/>
        <geom name="wall9" type="box" size="0.0025 0.0099 0.038" pos="-0.0000 -0.0325 0.038" quat="-0.707107 0 0 0.707107"
              group="0" density="1200" friction="1 0.005 0.0001" rgba="0.55 0.6 0.7 1"/>
        <geom name="wall10" type="box" size="0.0025 0.0099 0.038" pos="0.0163 -0.0281 0.038" quat="-0.866025 0 0 0.500000"
              group="0" density="1200" friction="1 0.005 0.0001" rgba="0.55 0.6 0.7 1"/>
        <geom name="wall11" type="box" size="0.0025 0.0099 0.038" pos="0.0281 -0.0163 0.038" quat="-0.965926 0 0 0.258819"
              group="0" density="1200" friction="1 0.005 0.0001" rgba="0.55 0.6 0.7 1"/>
        <geom name="top" type="cylinder" size="0.0355 0.003" pos="0 0 0.077" group="0" density="1200" friction="1 0.005 0.0001" rgba="0.55 0.6 0.7 1"/>
        <geom name="knob" type="box" size="0.012 0.012 0.015" pos="0 0 0.095" group="0" density="1200"
              friction="1.5 0.005 0.0001" rgba="0.55 0.6 0.7 1"/>
      </body>
      <site rgba="0 0 0 0" size="0.005" pos="0 0 0" name="bottom_site"/>
      <site rgba="0 0 0 0" size="0.005" pos="0 0 0.11" name="top_site"/>
      <site rgba="0 0 0 0" size="0.005" pos="0.035 0.035 0" name="horizontal_radius_site"/>
    </body>
  </worldbody>
</mujoco>
