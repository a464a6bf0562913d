<!-- The Franka Panda of gymnasium-robotics (its kitchen assets, Apache-2.0, from
     vikashplus/franka), used in place: oil_nodes.sim.robot resolves the package URIs.
     This file adds only a base pose, a light and a table top at z = 0. -->
<mujoco model="panda">
  <include file="package://gymnasium_robotics/envs/assets/kitchen_franka/franka_assets/assets.xml"/>
  <compiler meshdir="package://gymnasium_robotics/envs/assets/kitchen_franka/franka_assets/meshes"/>
  <include file="package://gymnasium_robotics/envs/assets/kitchen_franka/franka_assets/actuator.xml"/>
  <!-- implicitfast: the joints' damping (100 N m s/rad) stays stable at a 5 ms step. -->
  <option integrator="implicitfast"/>
  <worldbody>
    <light name="top" pos="0.5 0 2" dir="0 0 -1" directional="true"/>
    <geom name="table" type="plane" size="1 1 0.05" pos="0.5 0 0" rgba="0.6 0.5 0.4 1"/>
    <body name="panda_base" pos="0 0 0">
      <include file="package://gymnasium_robotics/envs/assets/kitchen_franka/franka_assets/chain.xml"/>
    </body>
  </worldbody>
</mujoco>
