# Reacher behind a camera: Reacher-v5 as in reacher.yaml, but the target point is
# not in the vector. A fixed camera looks straight down on the arena (the arm and
# the target, drawn for the camera as a 2 cm red marker: visual only, the physics is the
# reacher's); a policy must find the target in the image. Served by
# `sim_bridge` with task reacher_camera, which renders the camera offscreen and
# publishes sensor_msgs/Image on /camera/top/image_raw and the JPEG
# CompressedImage on /camera/top/image_raw/compressed. Its demonstrators act on
# reacher.yaml (they know the target), and its bags also hold /target, so the
# same corpus trains the state-based policy it is compared with.
version: 1
task: reacher_camera
description: >-
  Reacher-v5 two-joint arm (joint0 base, unlimited; joint1 elbow, +-3 rad):
  joint positions and velocities, and a top-down 84x84 RGB camera that sees
  the target.
rate_hz: 50                     # 1 / (timestep 0.01 s x frame_skip 2)
observation:                    # the vector: obs_dim 4; the camera is a key of its own
  - topic: /joint_states
    type: sensor_msgs/msg/JointState
    joints: [joint0, joint1]
    fields: [position, velocity]
    max_age_s: 0.06             # three control periods
  - image:
      name: top
      topic: /camera/top/image_raw/compressed
      type: sensor_msgs/msg/CompressedImage
      height: 84
      width: 84
      channels: rgb
      rate_hz: 25               # a frame every second control step
      max_age_s: 0.1            # two and a half camera periods
action:
  topic: /reacher/commands
  type: std_msgs/msg/Float64MultiArray
  joints: [joint0, joint1]      # normalized motor commands (gear 200)
  low: [-1.0, -1.0]
  high: [1.0, 1.0]
reward: {topic: /reward, type: std_msgs/msg/Float64}
episodes: {from: episode_events, topic: /episode}
labels: {default: unlabelled}
on_stale: drop
on_nonfinite: reject
