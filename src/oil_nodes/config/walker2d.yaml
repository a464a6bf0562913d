# Walker2d: gymnasium Walker2d-v5 (MuJoCo), a planar biped walking forward.
# Served by `sim_bridge` with task walker2d. One of the locomotion benchmarks:
# the observation is exactly gymnasium's observation vector.
# Every key is documented in docs/spec.md.
version: 1
task: walker2d
description: >-
  Walker2d-v5: the root's slides rootx (forward), rootz (torso height) and
  hinge rooty (torso pitch), and the right and left thigh, leg and foot
  hinges. Observation as gymnasium's: positions without rootx, then
  velocities clipped to +-10.
rate_hz: 125                    # 1 / (timestep 0.002 s x frame_skip 4)
observation:                    # obs_dim 17
  - topic: /joint_states
    type: sensor_msgs/msg/JointState
    joints: [rootx, rootz, rooty, thigh_joint, leg_joint, foot_joint,
             thigh_left_joint, leg_left_joint, foot_left_joint]
    fields: [position, velocity]
    omit: {position: [rootx]}   # gymnasium leaves the x position out
    clip: {velocity: [-10.0, 10.0]}
    max_age_s: 0.024            # three control periods
action:
  topic: /walker2d/commands
  type: std_msgs/msg/Float64MultiArray
  joints: [thigh_joint, leg_joint, foot_joint, thigh_left_joint, leg_left_joint, foot_left_joint]
  low: [-1.0, -1.0, -1.0, -1.0, -1.0, -1.0]   # the actuators' ctrlrange (gear 100)
  high: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
reward: {topic: /reward, type: std_msgs/msg/Float64}
episodes: {from: episode_events, topic: /episode}
labels: {default: unlabelled}
on_stale: drop
on_nonfinite: reject
