<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>ems_bringup</name>
  <version>0.1.0</version>
  <description>The ems command, params YAML and launch file of the EMS graph.</description>
  <maintainer email="ems@example.org">EMS team</maintainer>
  <license>Apache-2.0</license>
  <exec_depend>ems_sim</exec_depend>
  <exec_depend>ems_forecaster</exec_depend>
  <exec_depend>ems_optimizer</exec_depend>
  <exec_depend>ems_metrics</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-dask</exec_depend>
  <exec_depend>ems_core</exec_depend>
  <exec_depend>ems_site</exec_depend>
  <exec_depend>ems_gateway</exec_depend>
  <exec_depend>python3-foxglove-sdk-pip</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-pandas</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
