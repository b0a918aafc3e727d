# Stand-in for the real tf2_msgs where ROS 2 comes from the package registry, which does not
# publish it. Only TFMessage, wire-compatible with the real one (same name, same fields).
# tools/setup.sh builds it only where no tf2_msgs is importable, so it never shadows the real one.
cmake_minimum_required(VERSION 3.8)
project(tf2_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/TFMessage.msg"
  DEPENDENCIES geometry_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
