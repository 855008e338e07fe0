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
      publish_surface: true
      diagnostics_period_s: 1.0
      log_throttle_s: 5.0
      shutdown_drain_s: 10.0
      diagnostics_window: 100
      drop_warn_fraction: 0.1
      stall_timeout_s: 10.0
    graph:
      # the pose graph over all keyframes (docs/NODE.md, 'The pose graph'); the profiles
      # (config/profiles/) scale these to an object or a street
      odom_covariance: "auto"
      odom_sigma_trans_m: 0.01
      odom_sigma_trans_per_m: 0.03
      odom_sigma_rot_deg: 0.1
      odom_sigma_rot_per_deg: 0.03
      odom_sigma_rot_deg_per_m: 0.1
      anchor_sigma_m: 0.05
      anchor_per_m: 0.01
      anchor_sigma_deg: 0.5
      anchor_deg_per_m: 0.1
      anchor_min_per_m: 0.002
      anchor_min_deg_per_m: 0.02
      anchor_heading_lever: 1.0
      anchor_drift_factor: 3.0
      anchor_kernel_k: 2.0
      anchor_white_kernel_k: 5.0
      anchor_white_correlation: -0.25
      anchor_white_min_samples: 12
      anchor_white_min_m: 0.003
      anchor_white_min_deg: 0.03
      anchor_white_sigma_factor: 1.0
      anchor_white_max_bias_t: 3.0
      anchor_white_refute_loops: 2
      anchor_white_refute_m: 0.2
      anchor_white_refute_deg: 1.0
      anchor_white_refute_sigmas: 10.0
      anchor_gated_fraction: 0.0
      odom_kernel_k: 3.0
      prior_sigma_m: 0.001
      prior_sigma_deg: 0.01
      registration_point_sigma_m: 0.03
      registration_effective_points: 200.0
      registration_sigma_min_m: 0.002
      registration_sigma_min_deg: 0.02
      registration_degenerate_sigma_m: 0.02
      registration_degenerate_sigma_deg: 1.0
      registration_degenerate_ratio: 0.05
      registration_degenerate_ratio_rot: 0.0
      registration_max_points: 2500
      registration_max_distance_m: 0.5
      registration_kernel: "cauchy"
      registration_kernel_k: 3.0
      gate: true
      gate_margin: 1.0
      gate_support_sigma: 5.0
      gate_support_gain: 0.9
      loop_closure: true
      loop_radius_m: 10.0
      loop_min_gap_keyframes: 6
      loop_min_path_m: 3.0
      loop_every_keyframes: 2
      loop_submap_keyframes: 5
      loop_max_correspondence_m: 2.0
      loop_downsampling_m: 0.25
      loop_coarse_min_path_m: 30.0
      loop_inlier_distance_m: 0.2
      loop_min_inlier_ratio: 0.6
      loop_input_margin: 1.02
      loop_input_inlier_slack: 0.02
      loop_effective_points: 200.0
      loop_max_chi2: 30.0
      loop_iterations: 4
      loop_agreed_skip_keyframes: 0
      loop_agreed_error: 3.0
      relocate: true
      relocate_trigger: 0.7
      relocate_min_factor: 2.0
      relocate_min_fraction: 0.4
      relocate_velocity_tolerance: 0.3
      relocate_step_sigma: 10.0
      relocate_spike_keyframes: 3
      relocate_submap_keyframes: 5
      relinearize_threshold: 0.01
      extra_iterations: 1
      refuse_translation_m: 0.02
      refuse_rotation_deg: 0.2
      refuse_max_keyframes: 12
      refuse_max_keyframes_behind: 1   # node only: from half the cloud queue waiting down to one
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
