<!-- The Franka Emika Panda of the gymnasium-robotics wheel (envs/assets/kitchen_franka/franka_assets, Apache-2.0):
     its assets and kinematic chain, included from the installed package. The rig files rename its joints and
     bodies (robot:panda0_joint1 -> panda_joint1, panda0_link1 -> panda_link1). -->
<mujoco model="panda">
  <include file="pkg:gymnasium_robotics/envs/assets/kitchen_franka/franka_assets/assets.xml"/>
  <compiler meshdir="pkg:gymnasium_robotics/envs/assets/kitchen_franka/franka_assets/meshes"/>
  <worldbody>
    <include file="pkg:gymnasium_robotics/envs/assets/kitchen_franka/franka_assets/chain.xml"/>
  </worldbody>
</mujoco>
