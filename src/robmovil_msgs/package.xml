<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>robmovil_msgs</name>
  <version>1.0.0</version>
  <description>Messages of the course's omnidirectional robot, a drop-in for the course's own robmovil_msgs (its six messages with the same fields: EncoderTicks, Landmark, LandmarkArray, MultiEncoderTicks, Trajectory, TrajectoryPoint), plus the built-in simulator's lock-step acknowledgement (LockstepAck).</description>
  <maintainer email="maintainers@modelo-omnidireccional.org">modelo_omnidireccional maintainers</maintainer>
  <license>Apache-2.0</license>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>
  <depend>std_msgs</depend>
  <depend>geometry_msgs</depend>
  <depend>builtin_interfaces</depend>
  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
