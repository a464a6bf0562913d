# Panda push: the Franka Panda (config/robots/panda.yaml) pushes a 5 cm block to a
# goal on the table. Served by `sim_bridge` with task panda_push (oil_nodes/sim/arm.py).
# Every key is documented in README.md, "The task spec"; the robot in docs/your-robot.md.
version: 1
task: panda_push
description: >-
  Franka Panda (gymnasium-robotics MJCF), seven position-controlled joints; push the
  block within 3 cm of the goal. Joint positions and velocities, block and goal x, y.
rate_hz: 25                     # the robot description's control_rate_hz
observation:                    # obs_dim 18
  - topic: /joint_states
    type: sensor_msgs/msg/JointState
    joints: [robot:panda0_joint1, robot:panda0_joint2, robot:panda0_joint3, robot:panda0_joint4,
             robot:panda0_joint5, robot:panda0_joint6, robot:panda0_joint7]
    fields: [position, velocity]
    max_age_s: 0.12             # three control periods
  - topic: /block
    type: geometry_msgs/msg/PointStamped
    fields: [point.x, point.y]
    max_age_s: 0.12
  - topic: /goal
    type: geometry_msgs/msg/PointStamped
    fields: [point.x, point.y]
    max_age_s: 0.12
action:                         # joint position targets, as a joint trajectory controller takes them
  topic: /panda/joint_trajectory_controller/joint_trajectory
  type: trajectory_msgs/msg/JointTrajectory
  joints: [robot:panda0_joint1, robot:panda0_joint2, robot:panda0_joint3, robot:panda0_joint4,
           robot:panda0_joint5, robot:panda0_joint6, robot:panda0_joint7]
  fields: [positions]
  low: [-2.9671, -1.8326, -2.9671, -3.1416, -2.9671, -3.7525, -2.9671]   # the servos' ctrlrange
  high: [2.9671, 1.8326, 2.9671, 0.0, 2.9671, 2.1817, 2.9671]
reward: {topic: /reward, type: std_msgs/msg/Float64}
episodes: {from: episode_events, topic: /episode}
labels: {default: unlabelled}
on_stale: drop
on_nonfinite: reject
