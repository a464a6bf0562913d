# Inverted double pendulum: gymnasium InvertedDoublePendulum-v5 (MuJoCo), a
# cart on a rail with two hinged poles to balance upright, one actuated joint.
# Served by `sim_bridge` with task inverted_double_pendulum.
# Every key is documented in docs/spec.md.
version: 1
task: inverted_double_pendulum
description: >-
  InvertedDoublePendulum-v5: cart position (slider, +-1 m) and the two pole
  angles (hinge, hinge2; 0 = upright), with their velocities; one cart force.
rate_hz: 20                     # 1 / (timestep 0.01 s x frame_skip 5)
observation:                    # concatenated in this order (obs_dim 6)
  - topic: /joint_states
    type: sensor_msgs/msg/JointState
    joints: [slider, hinge, hinge2]
    fields: [position, velocity]
    max_age_s: 0.15             # three control periods
action:
  topic: /inverted_double_pendulum/commands
  type: std_msgs/msg/Float64MultiArray
  joints: [slider]              # normalized cart force (gear 500)
  low: [-1.0]                   # the actuator's ctrlrange
  high: [1.0]
reward: {topic: /reward, type: std_msgs/msg/Float64}
episodes: {from: episode_events, topic: /episode}
labels: {default: unlabelled}
on_stale: drop
on_nonfinite: reject
