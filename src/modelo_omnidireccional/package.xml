<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>modelo_omnidireccional</name>
  <version>1.0.0</version>
  <description>
    Odometry (Taheri et al. 2015), LiDAR post detection, landmark EKF localization, square
    trajectory following and a built-in simulator for a four-Mecanum-wheel robot.
  </description>
  <maintainer email="maintainers@modelo-omnidireccional.org">modelo_omnidireccional maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>robmovil_msgs</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>ros2launch</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <!-- the drop-in robmovil_msgs test computes the course messages' type hashes -->
  <test_depend>rosidl_adapter</test_depend>
  <test_depend>rosidl_generator_type_description</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
