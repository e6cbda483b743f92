<!-- Tabletop scene: the table top is the plane z = 0 (the robot stands on it at the
origin, facing +x); a backdrop and floor give the image a readable background. Colours
here are the `seen` defaults; the env overrides table/backdrop/floor rgba per episode. -->
<mujoco model="table">
  <worldbody>
    <light name="top" pos="0.4 0 1.5" dir="0 0 -1" directional="true" diffuse="0.45 0.45 0.45" ambient="0.25 0.25 0.25"/>
    <light name="key" pos="1.2 -0.6 1.2" dir="-0.6 0.4 -0.7" directional="true" diffuse="0.25 0.25 0.25"/>
    <!-- collision surface (invisible: alpha 0) + the visible table top (visual box) -->
    <geom name="table_plane" type="plane" size="0 0 1" contype="0" conaffinity="1"
          condim="3" friction="1 0.01 0.001" rgba="0 0 0 0"/>
    <geom name="table" type="box" size="0.55 0.7 0.02" pos="0.35 0 -0.02" contype="0" conaffinity="0"
          rgba="0.62 0.48 0.34 1"/>
    <geom name="floor" type="box" size="2.5 2.5 0.01" pos="0.3 0 -0.76" contype="0" conaffinity="0"
          rgba="0.30 0.32 0.36 1"/>
    <geom name="backdrop" type="box" size="0.01 2 1" pos="-0.6 0 0.5" contype="0" conaffinity="0"
          rgba="0.78 0.80 0.84 1"/>
  </worldbody>
</mujoco>
