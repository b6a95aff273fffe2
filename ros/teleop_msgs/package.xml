<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>teleop_msgs</name>
  <version>0.1.0</version>
  <description>The message types of teleop's run logs: teleop_msgs/msg/Tick (one per control tick) and
    teleop_msgs/msg/Input (one per accepted operator target). Build it to play every topic of a run folder with
    ros2 bag play; the definitions are the schemas the MCAP embeds (tests/unit/test_bag_metadata.py holds them equal).</description>
  <maintainer email="teleop@example.invalid">teleop</maintainer>
  <license>BSD-3-Clause</license>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>

  <depend>std_msgs</depend>
  <depend>geometry_msgs</depend>

  <exec_depend>rosidl_default_runtime</exec_depend>

  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
