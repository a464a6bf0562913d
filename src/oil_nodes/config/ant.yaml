# Ant: gymnasium Ant-v5 (MuJoCo) with include_cfrc_ext_in_observation=False,
# a quadruped on a floating base walking forward. Served by `sim_bridge` with
# task ant. One of the locomotion benchmarks: the observation is exactly
# gymnasium's observation vector (27 numbers, without the 78 contact forces
# that v5 appends by default).
# Every key is documented in docs/spec.md.
version: 1
task: ant
description: >-
  Ant-v5: the torso's free joint as nav_msgs/Odometry on /odom (pose in the
  world frame, twist in the torso frame) and geometry_msgs/TwistStamped on
  /torso/velocity (world frame), and the eight hip and ankle hinges on
  /joint_states. Observation as gymnasium's: torso height, orientation
  quaternion (w x y z), hinge positions, torso linear velocity (world),
  torso angular velocity (torso frame), hinge velocities.
rate_hz: 20                     # 1 / (timestep 0.01 s x frame_skip 5)
observation:                    # obs_dim 27, reordered by observation_order
  - topic: /odom
    type: nav_msgs/msg/Odometry
    fields: [pose.pose.position.z, pose.pose.orientation.w, pose.pose.orientation.x,
             pose.pose.orientation.y, pose.pose.orientation.z,
             twist.twist.angular.x, twist.twist.angular.y, twist.twist.angular.z]
    max_age_s: 0.15             # three control periods
  - topic: /torso/velocity
    type: geometry_msgs/msg/TwistStamped
    fields: [twist.linear.x, twist.linear.y, twist.linear.z]
    max_age_s: 0.15
  - topic: /joint_states
    type: sensor_msgs/msg/JointState
    joints: [hip_1, ankle_1, hip_2, ankle_2, hip_3, ankle_3, hip_4, ankle_4]
    fields: [position, velocity]
    max_age_s: 0.15
# gymnasium's order: qpos (without x, y), then qvel.
observation_order:
  - /odom/pose
  - /joint_states/position
  - /torso/velocity/twist.linear
  - /odom/twist.twist.angular
  - /joint_states/velocity
action:
  topic: /ant/commands
  type: std_msgs/msg/Float64MultiArray
  # the model's actuator order (gymnasium's action vector), normalized torques (gear 150)
  joints: [hip_4, ankle_4, hip_1, ankle_1, hip_2, ankle_2, hip_3, ankle_3]
  low: [-1.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0]   # the actuators' ctrlrange
  high: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
reward: {topic: /reward, type: std_msgs/msg/Float64}
episodes: {from: episode_events, topic: /episode}
labels: {default: unlabelled}
on_stale: drop
on_nonfinite: reject
