# Defaults of the refiner node, in ROS 2 parameter-file form. Pass with
#   refiner --ros-args --params-file config/refiner.yaml
# Each key mirrors a field of dsmnet_ros.config (dotted names).
refiner:
  ros__parameters: {}
