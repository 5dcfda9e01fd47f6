rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    flight_id: quadrotor_s1_f001
    source: reachaudit 0.1.0 simulate
    system: quadrotor
  duration:
    nanoseconds: 2990377766
  files:
  - duration:
      nanoseconds: 2990377766
    message_count: 796
    path: quadrotor_s1_f001.db3
    starting_time:
      nanoseconds_since_epoch: 1767312600002088561
  message_count: 796
  relative_file_paths:
  - quadrotor_s1_f001.db3
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1767312600002088561
  storage_identifier: sqlite3
  topics_with_message_count:
  - message_count: 290
    topic_metadata:
      name: /quad/rotor_speed
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/JointState
      type_description_hash: 
        RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
  - message_count: 29
    topic_metadata:
      name: /quad/battery
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/BatteryState
      type_description_hash: 
        RIHS01_4bee5dfce981c98faa6828b868307a0a73f992ed0789f374ee96c8f840e69741
  - message_count: 90
    topic_metadata:
      name: /quad/cmd
      offered_qos_profiles: []
      serialization_format: cdr
      type: std_msgs/msg/Float64
      type_description_hash: 
        RIHS01_705ba9c3d1a09df43737eb67095534de36fd426c0587779bda2bc51fe790182a
  - message_count: 299
    topic_metadata:
      name: /quad/pose
      offered_qos_profiles: []
      serialization_format: cdr
      type: geometry_msgs/msg/PoseStamped
      type_description_hash: 
        RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8
  - message_count: 88
    topic_metadata:
      name: /quad/reference
      offered_qos_profiles: []
      serialization_format: cdr
      type: geometry_msgs/msg/PointStamped
      type_description_hash: 
        RIHS01_4c0296af86e01e562e9e0405d138a01537247580076c58ea38d7923ac1045897
  version: 9
