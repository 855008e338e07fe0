# tf2_msgs/msg/TFMessage from the ROS 2 Jazzy PyPI wheels (built by launch_scripts/build_tf2_msgs.sh).
cmake_minimum_required(VERSION 3.16)
project(tf2_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(Python3 REQUIRED COMPONENTS Interpreter Development NumPy)

# The wheels' <pkg>__rosidl_generator_pyExport.cmake files name the include directories of the
# machine that built them (/opt/python/cp311-cp311/...), which CMake rejects as non-existent.
# Point every such imported target at this machine's Python and NumPy headers instead.
foreach(dep geometry_msgs std_msgs builtin_interfaces service_msgs action_msgs unique_identifier_msgs)
  if(TARGET ${dep}::${dep}__rosidl_generator_py)
    set_target_properties(${dep}::${dep}__rosidl_generator_py PROPERTIES
      INTERFACE_INCLUDE_DIRECTORIES "${Python3_INCLUDE_DIRS};${Python3_NumPy_INCLUDE_DIRS}")
  endif()
endforeach()

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/TFMessage.msg"
  DEPENDENCIES geometry_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
