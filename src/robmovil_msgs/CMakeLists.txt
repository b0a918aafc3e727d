cmake_minimum_required(VERSION 3.8)
project(robmovil_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(builtin_interfaces REQUIRED)

# The course's six messages (a drop-in for its robmovil_msgs: same names, same fields), then ours.
rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/EncoderTicks.msg"
  "msg/Landmark.msg"
  "msg/LandmarkArray.msg"
  "msg/MultiEncoderTicks.msg"
  "msg/Trajectory.msg"
  "msg/TrajectoryPoint.msg"
  "msg/LockstepAck.msg"
  DEPENDENCIES std_msgs geometry_msgs builtin_interfaces
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
