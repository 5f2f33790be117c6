rosbag2_bagfile_information:
  version: 9
  storage_identifier: mcap
  duration:
    nanoseconds: 6451361511
  starting_time:
    nanoseconds_since_epoch: 1797305705613635927
  message_count: 883
  topics_with_message_count:
  - topic_metadata:
      name: /vkd/observation
      type: sensor_msgs/msg/Image
      serialization_format: cdr
      offered_qos_profiles: &id001
      - history: 1
        depth: 100
        reliability: 1
        durability: 2
        deadline:
          sec: 9223372036
          nsec: 854775807
        lifespan:
          sec: 9223372036
          nsec: 854775807
        liveliness: 1
        liveliness_lease_duration:
          sec: 9223372036
          nsec: 854775807
        avoid_ros_namespace_conventions: false
      type_description_hash: RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47
    message_count: 220
  - topic_metadata:
      name: /vkd/features
      type: std_msgs/msg/Float32MultiArray
      serialization_format: cdr
      offered_qos_profiles: *id001
      type_description_hash: RIHS01_0599f6f85b4bfca379873a0b4375a0aca022156bd2d7021275d116ed1fa8bfe0
    message_count: 220
  - topic_metadata:
      name: /vkd/action
      type: sensor_msgs/msg/Joy
      serialization_format: cdr
      offered_qos_profiles: *id001
      type_description_hash: RIHS01_0d356c79cad3401e35ffeb75a96a96e08be3ef896b8b83841d73e890989372c5
    message_count: 220
  - topic_metadata:
      name: /vkd/transition
      type: sensor_msgs/msg/JointState
      serialization_format: cdr
      offered_qos_profiles: *id001
      type_description_hash: RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
    message_count: 220
  - topic_metadata:
      name: /vkd/episode
      type: diagnostic_msgs/msg/DiagnosticArray
      serialization_format: cdr
      offered_qos_profiles: *id001
      type_description_hash: RIHS01_5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e
    message_count: 3
  compression_format: ''
  compression_mode: ''
  relative_file_paths:
  - acrobot_seed0_3ep_0.mcap
  files:
  - path: acrobot_seed0_3ep_0.mcap
    starting_time:
      nanoseconds_since_epoch: 1797305705613635927
    duration:
      nanoseconds: 6451361511
    message_count: 883
  custom_data:
    teacher: models/teachers/acrobot_seed0.pt
    teacher_sha256: 243930ffb4d272914ae870955a29a2041345c5f95e6a5bd3d0c0a4b27e6898d6
    env_id: vkd/AcrobotPixels-v0
    renderer: fast
    seed: '0'
    episode_seeds: 0..2
    episodes: '3'
    vkd_version: 0.1.0
    git_commit: c0991043817a457619200273aaae65c379f43f22+dirty
    packages: '{"torch": "2.13.0+cpu", "gymnasium": "1.4.0", "pennylane": "0.45.1",
      "pennylane_lightning": "0.45.0", "rosbags": "0.11.9", "mcap": "1.6.0", "numpy":
      "2.4.6", "opencv-python-headless": "5.1.0.95", "stable_baselines3": "2.9.2",
      "ros-jazzy-rclpy": "7.1.6"}'
    command: /work/main/.venv/bin/vkd record --teacher models/teachers/acrobot_seed0.pt
      --env acrobot --episodes 3 --seed 0 --out bags/samples/acrobot_seed0_3ep
    python: 3.11.7
    created_unix: '1797305703'
  ros_distro: jazzy
