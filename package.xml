<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>dsmnet_ros</name>
  <version>0.1.0</version>
  <description>
    Online LiDAR map refinement with DSMNet: density-aware point cloud registration and
    geometry-aware point cloud sampling over sliding windows of keyframes, as a ROS 2 node,
    offline bag tools, an HPMB-style LiDAR simulator and a benchmark.
  </description>
  <maintainer email="dev@dsmnet-ros.invalid">dsmnet_ros developers</maintainer>
  <license>Apache-2.0</license>

  <buildtool_depend>ament_python</buildtool_depend>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <!-- /tf and /tf_static messages; built by launch_scripts/build_tf2_msgs.sh where no ROS provides it -->
  <exec_depend>tf2_msgs</exec_depend>
  <!-- optional: its broadcaster is used when tf2_ros imports -->
  <exec_depend condition="$ROS_DISTRO != ''">tf2_ros</exec_depend>

  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-trimesh</exec_depend>
  <!-- pip-only dependencies (rosdep keys of the python3-*-pip family) -->
  <exec_depend>python3-torch</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>
  <exec_depend>python3-ruamel.yaml</exec_depend>
  <exec_depend>python3-mcap-pip</exec_depend>
  <exec_depend>python3-mcap-ros2-support-pip</exec_depend>
  <exec_depend>python3-small-gicp-pip</exec_depend>
  <exec_depend>python3-kiss-icp-pip</exec_depend>
  <exec_depend>python3-fpsample-pip</exec_depend>
  <exec_depend>python3-embreex-pip</exec_depend>
  <exec_depend>python3-gtsam-pip</exec_depend>
  <exec_depend>python3-ray-pip</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
