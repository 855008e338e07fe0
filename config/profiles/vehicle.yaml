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
