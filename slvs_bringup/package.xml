<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>slvs_bringup</name>
  <version>0.1.0</version>
  <description>Start scripts, parameters, path optimizer, recording, reports and integration tests of SLVS.</description>
  <maintainer email="slvs@example.com">SLVS developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>slvs_msgs</exec_depend>
  <exec_depend>slvs_phase</exec_depend>
  <exec_depend>slvs_servo</exec_depend>
  <exec_depend>slvs_sim</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <!-- pip-only: rosdep pip keys (python3-<name>-pip); the bootstrap installs them into the venv -->
  <exec_depend>python3-rosbags-pip</exec_depend>
  <exec_depend>python3-abb-robot-client-pip</exec_depend>

  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
