<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>ems_site</name>
  <version>0.1.0</version>
  <description>A site: its folder format, loader, checker, CityLearn importer and live data providers.</description>
  <maintainer email="ems@example.org">EMS team</maintainer>
  <license>Apache-2.0</license>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-pandas</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-requests</exec_depend>
  <exec_depend>python3-entsoe-py-pip</exec_depend>
  <exec_depend>python3-pyarrow</exec_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
