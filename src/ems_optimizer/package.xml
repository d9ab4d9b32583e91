<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>ems_optimizer</name>
  <version>0.1.0</version>
  <description>Fixed Horizon Control optimiser node (CasADi).</description>
  <maintainer email="ems@example.org">EMS team</maintainer>
  <license>Apache-2.0</license>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>ems_msgs</exec_depend>
  <exec_depend>python3-casadi-pip</exec_depend>
  <exec_depend>python3-numba</exec_depend>
  <exec_depend>ems_core</exec_depend>
  <exec_depend>ems_site</exec_depend>
  <exec_depend>ems_metrics</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
