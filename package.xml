<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>dcubed_ros</name>
  <version>0.1.0</version>
  <description>
    D-Cubed trajectory optimisation (latent diffusion skills + cross-entropy selection against a batched
    MPM simulator) for dexterous deformable manipulation with a LEAP hand: planner, LEAP hand driver,
    MCAP recorder and replay nodes.
  </description>
  <maintainer email="maintainers@users.noreply.example">dcubed_ros developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>dcubed_msgs</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
