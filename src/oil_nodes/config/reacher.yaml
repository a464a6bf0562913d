# Reacher: gymnasium Reacher-v5 (MuJoCo), a two-joint planar arm reaching a
# target that moves every episode. Served by `sim_bridge` with task reacher.
# Every key is documented in docs/spec.md.
version: 1
task: reacher
description: >-
  Reacher-v5 two-joint arm (joint0 base, unlimited; joint1 elbow, +-3 rad),
  joint positions and velocities plus the target point in the world frame.
rate_hz: 50                     # 1 / (timestep 0.01 s x frame_skip 2)
observation:                    # concatenated in this order (obs_dim 6)
  - topic: /joint_states
    type: sensor_msgs/msg/JointState
    joints: [joint0, joint1]    # picked by name, in this order
    fields: [position, velocity]
    max_age_s: 0.06             # three control periods
  - topic: /target
    type: geometry_msgs/msg/PointStamped
    fields: [point.x, point.y]
    max_age_s: null             # set once per episode: never stale
action:
  topic: /reacher/commands
  type: std_msgs/msg/Float64MultiArray
  joints: [joint0, joint1]      # normalized motor commands (gear 200)
  low: [-1.0, -1.0]             # the actuators' ctrlrange
  high: [1.0, 1.0]
reward: {topic: /reward, type: std_msgs/msg/Float64}
episodes: {from: episode_events, topic: /episode}
labels: {default: unlabelled}   # expert episodes say so in their START event
on_stale: drop
on_nonfinite: reject
