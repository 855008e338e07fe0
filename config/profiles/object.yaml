# Profile 'object': an object of about 1 m scanned at about 2 m by a sparse 16/32-beam LiDAR
# (the HPMB protocol: rail steps of 5 cm, turntable steps of 5 deg).
#   refiner --ros-args -p profile:=object        (or: --params-file config/profiles/object.yaml)
#   dsmnet refine-bag capture.mcap --out refined.mcap --profile object
# A profile sets only the keys below; any parameter you set yourself (a value that differs from
# the built-in default, or a refine-bag --set) wins over the profile's value. dsmnet_ros.eval's
# benchmark reads this file for its object-scale table, so these are the benchmark's settings.
# Floats are written with a decimal point: ROS rejects an integer for a double parameter.
refiner:
  ros__parameters:
    keyframes:
      # every rail / turntable step is a keyframe; clouds keep every point (a frame has ~500)
      min_translation_m: 0.001
      min_rotation_deg: 0.5
      voxel_size_m: 0.0
      max_points: 20000
    window:
      size: 5
      stride: 2
    map:
      # finer than tau (1% of a ~1 m diagonal = 1 cm)
      voxel_size_m: 0.004
    input:
      max_range_m: 100.0
    backend:
      passthrough:
        voxel_size_m: 0.0
      gicp:
        # among 1-3 cm downsampling and 5-10 cm correspondences, the best mean F@1% on TRAINING
        # seeds (chair#1, quadruped#2; VLP-16, GICP priors): 0.266 vs 0.247 for passthrough
        downsampling_m: 0.01
        max_correspondence_m: 0.05
        max_correction_m: 0.1
        max_correction_deg: 5.0
        output_voxel_m: 0.0
      mls:
        # 4 cm and 8 cm radii gave the same mean F on the training seeds; 4 cm is cheaper
        search_radius: 0.04
        polynomial_order: 2
        max_neighbors: 40
      balm:
        # few points per voxel and 1-3 cm range noise: large voxels, many points per plane, a
        # weak plane term and a tight odometry prior. Chosen on TRAINING seeds (chair#1,
        # quadruped#2, table#3; VLP-16; GICP and KISS priors) among 11 variants, never on
        # the held-out EVAL_SEEDS.
        voxel_size: 0.35
        max_depth: 1
        min_points_per_voxel: 30
        planarity_ratio: 0.1
        plane_sigma_m: 0.05
        prior_sigma_m: 0.02
        prior_sigma_deg: 1.0
        max_points_per_frame: 3000
    graph:
      # object scale: a VLP-16 sees an object at 2 m in ~500 points per frame, with 1-3 cm range
      # noise; everything metric shrinks with the scene. Chosen on TRAINING seeds only.
      odom_sigma_trans_m: 0.002
      odom_sigma_trans_per_m: 0.03
      odom_sigma_rot_deg: 0.05
      odom_sigma_rot_per_deg: 0.03
      odom_sigma_rot_deg_per_m: 0.5
      registration_point_sigma_m: 0.02
      # weak window registrations: at this scale a 16-beam GICP step is off by ~1 deg / 2-3 cm
      # (measured on training seeds), no better than the odometry; loops over submaps carry more
      registration_effective_points: 5.0
      registration_sigma_min_m: 0.0005
      registration_degenerate_sigma_m: 0.01
      registration_max_distance_m: 0.05
      registration_max_points: 2500
      # no re-localisation at object scale: consecutive turntable views overlap too unevenly for
      # the trigger (24 false re-localisations on train quadruped#1 gt+noise, ATE 7x); its runners
      # drift smoothly
      relocate: false
      loop_radius_m: 0.8
      loop_min_gap_keyframes: 10
      loop_min_path_m: 1.0
      loop_every_keyframes: 2
      loop_submap_keyframes: 5
      loop_max_correspondence_m: 0.1
      loop_downsampling_m: 0.01
      loop_coarse_min_path_m: 2.0
      loop_inlier_distance_m: 0.01
      loop_min_inlier_ratio: 0.6
      loop_effective_points: 50.0
      loop_agreed_skip_keyframes: 0
      # object scale: a window registration is no better than the odometry (~1 deg / 2-3 cm per
      # step), so any direction more than 2 odometry sigmas off must be preferred by the scan
      gate_support_sigma: 2.0
      anchor_sigma_m: 0.01
      anchor_per_m: 0.01
      anchor_sigma_deg: 0.3
      anchor_deg_per_m: 0.2
      anchor_gated_fraction: 0.0
      anchor_white_min_m: 0.0008
      anchor_white_min_deg: 0.01
      # the heading lever (path^2 growth of the translation anchors) is a vehicle's: around a
      # turntable it loosened the anchors and harmed train chair#3/gicp (F 0.268 -> 0.194)
      anchor_heading_lever: 0.0
      refuse_translation_m: 0.002
      refuse_rotation_deg: 0.1
      refuse_max_keyframes: 12
