rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data: null
  duration:
    nanoseconds: 57400000000
  files:
  - duration:
      nanoseconds: 57400000000
    message_count: 5762
    path: panda_push_mixed_mcap.mcap
    starting_time:
      nanoseconds_since_epoch: 40000000
  message_count: 5762
  relative_file_paths:
  - panda_push_mixed_mcap.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 40000000
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 1436
    topic_metadata:
      name: /joint_states
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/JointState
      type_description_hash: 
        RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
  - message_count: 1436
    topic_metadata:
      name: /tf
      offered_qos_profiles: []
      serialization_format: cdr
      type: tf2_msgs/msg/TFMessage
      type_description_hash: 
        RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087
  - message_count: 0
    topic_metadata:
      name: /tf_static
      offered_qos_profiles: []
      serialization_format: cdr
      type: tf2_msgs/msg/TFMessage
      type_description_hash: 
        RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087
  - message_count: 1436
    topic_metadata:
      name: /panda/joint_trajectory_controller/joint_trajectory
      offered_qos_profiles: []
      serialization_format: cdr
      type: trajectory_msgs/msg/JointTrajectory
      type_description_hash: 
        RIHS01_179b33eba59d676f6d967ac71fe35e7ca2f64b2f3928f4a018cec115e213796e
  - message_count: 1418
    topic_metadata:
      name: /reward
      offered_qos_profiles: []
      serialization_format: cdr
      type: std_msgs/msg/Float64
      type_description_hash: 
        RIHS01_705ba9c3d1a09df43737eb67095534de36fd426c0587779bda2bc51fe790182a
  - message_count: 36
    topic_metadata:
      name: /episode
      offered_qos_profiles: []
      serialization_format: cdr
      type: oil_msgs/msg/EpisodeEvent
      type_description_hash: 
        RIHS01_74f8672fb6b6c5daa81bd956d89158ea54225899b1b024193154e9517bd7d9bf
  version: 9
