# Panda push: the Franka Panda (config/robots/panda.yaml) pushes a 5 cm block to a
# goal on the table. Served by `sim_bridge` with task panda_push (oil_nodes/sim/arm.py).
# Every key is documented in README.md, "The task spec"; the robot in docs/your-robot.md.
version: 1
task: panda_push
description: >-
  Franka Panda (gymnasium-robotics MJCF), seven position-controlled joints; push the
  block within 3 cm of the goal. Joint positions and velocities, block and goal x, y, the wrist's position;
  joint targets as steps from the measured positions.
rate_hz: 25                     # the robot description's control_rate_hz
observation:                    # obs_dim 21
  - topic: /joint_states
    type: sensor_msgs/msg/JointState
    joints: [robot:panda0_joint1, robot:panda0_joint2, robot:panda0_joint3, robot:panda0_joint4,
             robot:panda0_joint5, robot:panda0_joint6, robot:panda0_joint7]
    fields: [position, velocity]
    max_age_s: 0.12             # three control periods
  - tf: {parent: world, child: block}
    fields: [position.x, position.y]
    max_age_s: 0.12
  - tf: {parent: world, child: goal}
    fields: [position.x, position.y]
    max_age_s: 0.12
  - tf: {parent: world, child: panda0_link7}   # the wrist, from the arm's /tf
    fields: [position.x, position.y, position.z]
    max_age_s: 0.12
action:                         # joint position targets, as a joint trajectory controller takes them
  topic: /panda/joint_trajectory_controller/joint_trajectory
  type: trajectory_msgs/msg/JointTrajectory
  joints: [robot:panda0_joint1, robot:panda0_joint2, robot:panda0_joint3, robot:panda0_joint4,
           robot:panda0_joint5, robot:panda0_joint6, robot:panda0_joint7]
  fields: [positions]
  # The box a policy may command, inside the servos' ctrlrange ([-2.97, 2.97] ... [-3.75, 2.18]):
  # the expert's joint targets over 20 episodes plus 0.3 rad. A fifth of the ctrlrange's width,
  # so a policy's squashed output resolves the few milliradians a push needs.
  low: [-0.35, -0.4, -0.5, -3.06, -0.35, 0.5, -2.92]
  high: [0.55, 0.93, 0.31, -1.6, 0.42, 1.64, -1.82]
  # Policies model each target's step from the joint's measured position: the expert's
  # largest steps over 40 episodes times 1.5.
  relative_to: /joint_states/position
  max_step: [0.09, 0.2, 0.08, 0.23, 0.11, 0.35, 0.33]
reward: {topic: /reward, type: std_msgs/msg/Float64}
episodes: {from: episode_events, topic: /episode}
labels: {default: unlabelled}
on_stale: drop
on_nonfinite: reject
