<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>dcubed_msgs</name>
  <version>0.1.0</version>
  <description>
    Interfaces of dcubed_ros: the OptimisationProgress message, the Plan action (run a D-Cubed
    optimisation) and the ExecuteTrajectory action (a FollowJointTrajectory-like action for the LEAP
    hand driver).
  </description>
  <maintainer email="maintainers@users.noreply.example">dcubed_ros developers</maintainer>
  <license>Apache-2.0</license>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>

  <depend>action_msgs</depend>
  <depend>builtin_interfaces</depend>
  <depend>std_msgs</depend>
  <depend>trajectory_msgs</depend>
  <depend>sensor_msgs</depend>

  <exec_depend>rosidl_default_runtime</exec_depend>

  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
