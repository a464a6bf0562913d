# The Franka Panda (7 joints plus a two-finger gripper) from gymnasium-robotics'
# MJCF, behind sim_bridge as ros2_control's controllers would present it.
# Every key: docs/your-robot.md.
robot: panda
description: Franka Panda, gymnasium-robotics kitchen_franka assets, position-controlled joints.
mjcf: panda.xml                  # relative to this file; it includes the package's files in place
joints:                          # published on /joint_states in the model's order
  [robot:panda0_joint1, robot:panda0_joint2, robot:panda0_joint3, robot:panda0_joint4,
   robot:panda0_joint5, robot:panda0_joint6, robot:panda0_joint7,
   robot:panda0_finger_joint1, robot:panda0_finger_joint2]
command:
  mode: position                 # the MJCF's <position> servos (kp 870 / 120)
  actuators: [panda0_joint1, panda0_joint2, panda0_joint3, panda0_joint4, panda0_joint5,
              panda0_joint6, panda0_joint7]
  hold: {r_gripper_finger_joint: 0.0, l_gripper_finger_joint: 0.0}   # gripper closed
  forward_topic: /panda/forward_position_controller/commands
  trajectory_topic: /panda/joint_trajectory_controller/joint_trajectory
tf:
  frame: world
  bodies: [panda0_link0, panda0_link1, panda0_link2, panda0_link3, panda0_link4, panda0_link5,
           panda0_link6, panda0_link7, panda0_leftfinger, panda0_rightfinger]
cameras:
  - {name: front, lookat: [0.5, 0.0, 0.05], distance: 1.1, azimuth: 180.0, elevation: -35.0}
control_rate_hz: 25
physics_steps: 8                 # 5 ms physics steps
gravity_compensation: true       # Franka's controller compensates gravity
