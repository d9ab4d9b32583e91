<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>ems_gateway</name>
  <version>0.1.0</version>
  <description>Building gateway community node: Modbus TCP meter and battery, safety envelope, wall-clock observations, MCAP log.</description>
  <maintainer email="ems@example.org">EMS team</maintainer>
  <license>Apache-2.0</license>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>ems_msgs</exec_depend>
  <exec_depend>ems_sim</exec_depend>
  <exec_depend>python3-pymodbus</exec_depend>
  <exec_depend>python3-pysunspec2-pip</exec_depend>
  <exec_depend>python3-serial</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>ems_core</exec_depend>
  <exec_depend>ems_site</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-pandas</exec_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
