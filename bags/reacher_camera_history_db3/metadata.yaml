rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data: null
  duration:
    nanoseconds: 10180000000
  files:
  - duration:
      nanoseconds: 10180000000
    message_count: 2310
    path: reacher_camera_history_db3.db3
    starting_time:
      nanoseconds_since_epoch: 20000000
  message_count: 2310
  relative_file_paths:
  - reacher_camera_history_db3.db3
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 20000000
  storage_identifier: sqlite3
  topics_with_message_count:
  - message_count: 510
    topic_metadata:
      name: /joint_states
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/JointState
      type_description_hash: 
        RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
  - message_count: 260
    topic_metadata:
      name: /camera/top/image_raw/compressed
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/CompressedImage
      type_description_hash: 
        RIHS01_15640771531571185e2efc8a100baf923961a4d15d5569652e6cb6691e8e371a
  - message_count: 510
    topic_metadata:
      name: /reacher/commands
      offered_qos_profiles: []
      serialization_format: cdr
      type: std_msgs/msg/Float64MultiArray
      type_description_hash: 
        RIHS01_1025ddc6b9552d191f89ef1a8d2f60f3d373e28b283d8891ddcc974e8c55397f
  - message_count: 500
    topic_metadata:
      name: /reward
      offered_qos_profiles: []
      serialization_format: cdr
      type: std_msgs/msg/Float64
      type_description_hash: 
        RIHS01_705ba9c3d1a09df43737eb67095534de36fd426c0587779bda2bc51fe790182a
  - message_count: 20
    topic_metadata:
      name: /episode
      offered_qos_profiles: []
      serialization_format: cdr
      type: oil_msgs/msg/EpisodeEvent
      type_description_hash: 
        RIHS01_74f8672fb6b6c5daa81bd956d89158ea54225899b1b024193154e9517bd7d9bf
  - message_count: 510
    topic_metadata:
      name: /target
      offered_qos_profiles: []
      serialization_format: cdr
      type: geometry_msgs/msg/PointStamped
      type_description_hash: 
        RIHS01_4c0296af86e01e562e9e0405d138a01537247580076c58ea38d7923ac1045897
  version: 9
