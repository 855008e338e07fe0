# Profile 'vehicle': a street drive or a KITTI-like sequence (16- to 64-beam LiDAR on a car).
#   refiner --ros-args -p profile:=vehicle       (or: --params-file config/profiles/vehicle.yaml)
#   dsmnet refine-bag drive.mcap --out refined.mcap --profile vehicle
# A profile sets only the keys below; any parameter you set yourself (a value that differs from
# the built-in default, or a refine-bag --set) wins over the profile's value. dsmnet_ros.eval's
# benchmark reads this file for its vehicle-scale table, so these are the benchmark's settings.
# Floats are written with a decimal point: ROS rejects an integer for a double parameter.
refiner:
  ros__parameters:
    keyframes:
      min_translation_m: 0.5
      min_rotation_deg: 5.0
      voxel_size_m: 0.1
      max_points: 20000
    window:
      size: 5
      stride: 2
    map:
      voxel_size_m: 0.1
    input:
      max_range_m: 100.0
    backend:
      passthrough:
        voxel_size_m: 0.0
      gicp:
        downsampling_m: 0.25
        max_correspondence_m: 1.0
        max_correction_m: 1.0
        max_correction_deg: 10.0
        output_voxel_m: 0.05
      mls:
        search_radius: 0.3
        polynomial_order: 2
        max_neighbors: 30
      balm:
        voxel_size: 1.0
        max_depth: 2
        min_points_per_voxel: 10
        planarity_ratio: 0.04
        plane_sigma_m: 0.02
        prior_sigma_m: 0.05
        prior_sigma_deg: 2.0
        max_points_per_frame: 6000
    graph:
      # street scale: the built-in defaults (dsmnet_ros.config.GraphConfig), listed so that this
      # file sets the same keys as object.yaml. Chosen on TRAINING seeds only.
      odom_sigma_trans_m: 0.01
      odom_sigma_trans_per_m: 0.03
      odom_sigma_rot_deg: 0.1
      odom_sigma_rot_per_deg: 0.03
      odom_sigma_rot_deg_per_m: 0.1
      registration_point_sigma_m: 0.03
      registration_effective_points: 200.0
      registration_sigma_min_m: 0.002
      registration_degenerate_sigma_m: 0.02
      registration_max_distance_m: 0.5
      registration_max_points: 1200
      relocate: true
      loop_radius_m: 10.0
      loop_min_gap_keyframes: 6
      loop_min_path_m: 3.0
      loop_every_keyframes: 3
      loop_submap_keyframes: 5
      loop_max_correspondence_m: 2.0
      loop_downsampling_m: 0.35
      loop_coarse_min_path_m: 30.0
      loop_inlier_distance_m: 0.2
      loop_min_inlier_ratio: 0.6
      anchor_sigma_m: 0.05
      anchor_per_m: 0.01
      anchor_sigma_deg: 0.5
      anchor_deg_per_m: 0.1
      anchor_gated_fraction: 0.7
      anchor_white_min_m: 0.003
      anchor_white_min_deg: 0.03
      anchor_heading_lever: 1.0
      refuse_translation_m: 0.05
      refuse_rotation_deg: 0.2
      refuse_max_keyframes: 12
      loop_effective_points: 200.0
      loop_agreed_skip_keyframes: 15
      gate_support_sigma: 5.0
