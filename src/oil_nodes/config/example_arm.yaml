# Example task spec: a two-joint arm reaching a target in the plane.
# Every key is documented in docs/spec.md.
version: 1
task: arm_reach
description: Two-joint arm, joint positions and velocities plus the target point.
rate_hz: 50                     # the control rate: observations are sampled here
observation:                    # concatenated in this order
  - topic: /joint_states
    type: sensor_msgs/msg/JointState
    joints: [shoulder, elbow]   # picked by name, in this order
    fields: [position, velocity]
    max_age_s: 0.05             # older than this at a sample: the sample is stale
  - topic: /target
    type: geometry_msgs/msg/PointStamped
    fields: [point.x, point.y]
    max_age_s: null             # set once per episode: never stale
action:
  topic: /arm_controller/commands
  type: std_msgs/msg/Float64MultiArray
  joints: [shoulder, elbow]     # order the controller expects
  low: [-1.0, -1.0]
  high: [1.0, 1.0]
reward: {topic: /reward, type: std_msgs/msg/Float64}
episodes: {from: episode_events, topic: /episode}
labels: {default: unlabelled}   # expert episodes say so in their START event
on_stale: drop                  # drop stale samples (or: keep, flagged)
on_nonfinite: reject            # NaN/inf in a bag fails ingest (or: drop, counted)
