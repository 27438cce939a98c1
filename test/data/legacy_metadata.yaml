rosbag2_bagfile_information:
  version: 9
  storage_identifier: mcap
  duration:
    nanoseconds: 3000000000
  starting_time:
    nanoseconds_since_epoch: 1700000000000000000
  message_count: 631
  topics_with_message_count:
    - topic_metadata:
        name: /joint_states
        type: sensor_msgs/msg/JointState
        serialization_format: cdr
        offered_qos_profiles:
          - history: keep_last
            depth: 1000
            reliability: reliable
            durability: volatile
            deadline:
              sec: 9223372036
              nsec: 854775807
            lifespan:
              sec: 9223372036
              nsec: 854775807
            liveliness: automatic
            liveliness_lease_duration:
              sec: 9223372036
              nsec: 854775807
            avoid_ros_namespace_conventions: false
        type_description_hash: RIHS01_0123456789abcdef0123456789abcdef0123456789abcdef0123456789abcdef
      message_count: 608
    - topic_metadata:
        name: /force_torque_sensor_broadcaster/wrench
        type: geometry_msgs/msg/WrenchStamped
        serialization_format: cdr
        offered_qos_profiles:
          - history: keep_all
            depth: 0
            reliability: best_effort
            durability: transient_local
            deadline:
              sec: 1
              nsec: 500
            lifespan:
              sec: 2
              nsec: 500000000
            liveliness: manual_by_topic
            liveliness_lease_duration:
              sec: 3
              nsec: 4
            avoid_ros_namespace_conventions: true
          - history: unknown
            depth: 7
            reliability: unknown
            durability: unknown
            deadline:
              sec: 0
              nsec: 0
            lifespan:
              sec: 9223372036
              nsec: 854775807
            liveliness: unknown
            liveliness_lease_duration:
              sec: 0
              nsec: 1
            avoid_ros_namespace_conventions: false
        type_description_hash: ""
      message_count: 0
    - topic_metadata:
        name: /status
        type: std_msgs/msg/String
        serialization_format: cdr
        offered_qos_profiles: []
        type_description_hash: ""
      message_count: 23
  compression_format: ""
  compression_mode: ""
  relative_file_paths:
    - run_0.mcap
    - run_1.mcap
  files:
    - path: run_0.mcap
      starting_time:
        nanoseconds_since_epoch: 1700000000000000000
      duration:
        nanoseconds: 3000000000
      message_count: 631
    - path: run_1.mcap
      starting_time:
        nanoseconds_since_epoch: 9223372036854775807
      duration:
        nanoseconds: 0
      message_count: 0
  custom_data: ~
  ros_distro: jazzy
---
rosbag2_bagfile_information:
  version: 9
  storage_identifier: mcap
  duration:
    nanoseconds: 0
  starting_time:
    nanoseconds_since_epoch: 0
  message_count: 1
  topics_with_message_count:
    - topic_metadata:
        name: /joint_states
        type: sensor_msgs/msg/JointState
        serialization_format: cdr
        offered_qos_profiles:
          - history: keep_last
            depth: 1000
            reliability: reliable
            durability: volatile
            deadline:
              sec: 9223372036
              nsec: 854775807
            lifespan:
              sec: 9223372036
              nsec: 854775807
            liveliness: automatic
            liveliness_lease_duration:
              sec: 9223372036
              nsec: 854775807
            avoid_ros_namespace_conventions: false
        type_description_hash: RIHS01_0123456789abcdef0123456789abcdef0123456789abcdef0123456789abcdef
      message_count: 608
  compression_format: ""
  compression_mode: ""
  relative_file_paths:
    - b_0.mcap
  files:
    - path: b_0.mcap
      starting_time:
        nanoseconds_since_epoch: 0
      duration:
        nanoseconds: 0
      message_count: 1
  custom_data: ~
  ros_distro: jazzy
---
rosbag2_bagfile_information:
  version: 9
  storage_identifier: mcap
  duration:
    nanoseconds: 0
  starting_time:
    nanoseconds_since_epoch: 9223372036854775807
  message_count: 0
  topics_with_message_count: []
  compression_format: ""
  compression_mode: ""
  relative_file_paths: []
  files: []
  custom_data: ~
  ros_distro: jazzy
---
rosbag2_bagfile_information:
  version: 9
  storage_identifier: mcap
  duration:
    nanoseconds: 0
  starting_time:
    nanoseconds_since_epoch: 9223372036854775807
  message_count: 0
  topics_with_message_count:
    - topic_metadata:
        name: /status
        type: std_msgs/msg/String
        serialization_format: cdr
        offered_qos_profiles: []
        type_description_hash: ""
      message_count: 23
  compression_format: ""
  compression_mode: ""
  relative_file_paths:
    - e_0.mcap
  files:
    - path: e_0.mcap
      starting_time:
        nanoseconds_since_epoch: 9223372036854775807
      duration:
        nanoseconds: 0
      message_count: 0
  custom_data: ~
  ros_distro: jazzy
---
