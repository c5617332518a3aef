<mujoco model="button">
  <!-- A push button fixed to the table: a dark housing and a blue cap on a spring-loaded slide joint.
       The stem is visual only (no collision), so the cap can travel down without touching the housing.
       The end stop is stiff (solreflimit at MuJoCo's safe minimum of two 2 ms steps): a hard push stops
       the cap near its 16 mm travel instead of sinking past it into the housing. -->
  <worldbody>
    <body>
      <body name="object">
        <geom name="housing" type="box" size="0.045 0.045 0.012" pos="0 0 0.012" rgba="0.22 0.22 0.25 1"
              group="0" friction="1 0.005 0.0001" solref="0.004 1"/>
        <geom name="stem" type="cylinder" size="0.014 0.009" pos="0 0 0.033" rgba="0.15 0.15 0.17 1"
              group="1" contype="0" conaffinity="0"/>
        <body name="cap" pos="0 0 0.042">
          <joint name="press" type="slide" axis="0 0 1" range="-0.016 0" limited="true"
                 stiffness="700" springref="0" damping="6" armature="0.002"
                 solreflimit="0.004 1" solimplimit="0.99 0.999 0.0005"/>
          <geom name="cap" type="cylinder" size="0.024 0.008" pos="0 0 0.008" rgba="0.08 0.28 0.95 1"
                group="0" mass="0.02" friction="1.2 0.005 0.0001" solref="0.004 1"/>
        </body>
      </body>
      <site rgba="0 0 0 0" size="0.005" pos="0 0 0" name="bottom_site"/>
      <site rgba="0 0 0 0" size="0.005" pos="0 0 0.058" name="top_site"/>
      <site rgba="0 0 0 0" size="0.005" pos="0.045 0.045 0" name="horizontal_radius_site"/>
    </body>
  </worldbody>
</mujoco>
