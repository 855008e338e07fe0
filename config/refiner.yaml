# Defaults of the refiner node, in ROS 2 parameter-file form:
#   refiner --ros-args --params-file config/refiner.yaml
# dsmnet_ros.config.load_config() reads the same file for the offline tools (dsmnet refine-bag).
# Each key mirrors a field of dsmnet_ros.config.RefinerConfig (dotted ROS names such as
# keyframes.min_translation_m); docs/NODE.md lists them with their ranges.
# Floats are written with a decimal point: ROS rejects an integer for a double parameter.
refiner:
  ros__parameters:
    # settings for one scale (config/profiles/object.yaml, vehicle.yaml); 'auto' chooses from
    # the first cloud. A value set below that differs from the built-in default wins over it.
    profile: "auto"
    frames:
      map_frame: "map"
      odom_frame: "odom"
      sensor_frame: ""
      cloud_frame: "auto"
      # T_child_cloud "x y z roll pitch yaw" (m, rad) when nobody publishes it on /tf_static
      cloud_extrinsic: ""
    input:
      reliability: "reliable"   # best_effort for drivers that publish best-effort (docs/NODE.md)
      qos_depth: 50
      cloud_queue_size: 20
      odom_queue_size: 2000
      min_range_m: 0.0
      max_range_m: 100.0
      deskew: false
    sync:
      tolerance_s: 0.05
      max_gap_s: 0.5
      max_pending_clouds: 50
      odom_history_s: 10.0
      time_jump_back_s: 1.0
    keyframes:
      min_translation_m: 0.5
      min_rotation_deg: 10.0
      max_interval_s: 2.0
      voxel_size_m: 0.1
      max_points: 20000
    window:
      size: 5
      stride: 2
    map:
      voxel_size_m: 0.1
      max_voxels: 2000000
      publish_period_s: 2.0
    output:
      output_dir: "dsmnet_output"
      save_on_shutdown: false
      publish_tf: true
      diagnostics_period_s: 1.0
      log_throttle_s: 5.0
      shutdown_drain_s: 10.0
      diagnostics_window: 100
      drop_warn_fraction: 0.1
      stall_timeout_s: 10.0
    backend:
      # gicp by default. dsmnet (the trained model in dsmnet_ros/model/weights) is opt-in:
      # with the shipped weights it makes maps worse than the raw odometry on our benchmark
      # (docs/RESULTS.md). Others: passthrough, mls, balm. Every backend's options are ROS
      # parameters backend.<name>.<field> (at their defaults unless listed here).
      name: "gicp"
      gicp:
        registration_type: "GICP"
        downsampling_m: 0.25
        max_correspondence_m: 1.0
        max_iterations: 20
        num_threads: 1
        max_correction_m: 1.0
        max_correction_deg: 10.0
        output_voxel_m: 0.05
      passthrough:
        voxel_size_m: 0.05
