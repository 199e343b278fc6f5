<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>tf2_msgs</name>
  <version>0.0.0</version>
  <description>
    Stand-in for ROS 2 Jazzy's tf2_msgs, which is not on PyPI: only msg/TFMessage.msg, verbatim
    from Jazzy, so its type hash (and the DDS type) equals upstream's. scripts/install.sh of
    liteloc_ros builds it only where `import tf2_msgs` fails; prefer the real package wherever
    ROS is installed.
  </description>
  <maintainer email="liteloc@example.com">The liteloc_ros Authors</maintainer>
  <license>Apache-2.0</license>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>

  <depend>geometry_msgs</depend>

  <exec_depend>rosidl_default_runtime</exec_depend>

  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
