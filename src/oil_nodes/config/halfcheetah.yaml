# HalfCheetah: gymnasium HalfCheetah-v5 (MuJoCo), a planar two-legged runner.
# Served by `sim_bridge` with task halfcheetah. One of the locomotion
# benchmarks: the observation is exactly gymnasium's observation vector.
# Every key is documented in docs/spec.md.
version: 1
task: halfcheetah
description: >-
  HalfCheetah-v5: the root's slides rootx (forward), rootz and hinge rooty,
  and the back (b) and front (f) thigh, shin and foot hinges. Observation as
  gymnasium's: positions without rootx, then velocities (not clipped).
rate_hz: 20                     # 1 / (timestep 0.01 s x frame_skip 5)
observation:                    # obs_dim 17
  - topic: /joint_states
    type: sensor_msgs/msg/JointState
    joints: [rootx, rootz, rooty, bthigh, bshin, bfoot, fthigh, fshin, ffoot]
    fields: [position, velocity]
    omit: {position: [rootx]}   # gymnasium leaves the x position out
    max_age_s: 0.15             # three control periods
action:
  topic: /halfcheetah/commands
  type: std_msgs/msg/Float64MultiArray
  joints: [bthigh, bshin, bfoot, fthigh, fshin, ffoot]   # normalized torques
  low: [-1.0, -1.0, -1.0, -1.0, -1.0, -1.0]   # the actuators' ctrlrange
  high: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
reward: {topic: /reward, type: std_msgs/msg/Float64}
episodes: {from: episode_events, topic: /episode}
labels: {default: unlabelled}
on_stale: drop
on_nonfinite: reject
