# register_node parameters (also read by `hd2reg odometry --config`).
# Every key is declared by the node from hd2reg_ros/config.py; `hd2reg config` lists them with defaults.
register_node:
  ros__parameters:
    preprocess:
      min_range: 1.0
      max_range: 100.0
      max_points: 0
      min_points: 200
    registration:
      backend: fpfh
      seed: 0
      threads: 0
    fpfh:
      voxel_size: 0.5
      normal_radius: 1.0
      feature_radius: 2.5
      ransac_distance: 0.75
      ransac_max_iterations: 100000
      ransac_confidence: 0.999
      mutual_filter: true
      icp_voxel_size: 0.3
      icp_distance: 1.0
      icp_max_iterations: 50
      min_fitness: 0.2
    odometry:
      step: 1
      max_translation_m: 5.0
      max_rotation_deg: 20.0
      max_prior_deviation_m: 2.0
      max_bridged_frames: 3
      use_prior_as_initial_guess: true
    node:
      mode: consecutive
      input_topic: points
      odom_topic: odom
      transform_topic: ~/transform
      odom_frame: odom
      base_frame: base_link
      extrinsic_base_lidar:
      - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 1.0
      publish_tf: true
      qos_reliability: best_effort
      qos_depth: 5
      queue_size: 4
      offline: false
      position_covariance_floor: 0.0001
      orientation_covariance_floor: 1.0e-06
