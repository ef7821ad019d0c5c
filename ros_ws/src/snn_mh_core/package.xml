<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>snn_mh_core</name>
  <version>0.1.0</version>
  <description>ROS-free core of MH-SNN training: the LIF network, Metropolis-Hastings, the training procedure, episode runners, the run folder and the in-process mode.</description>
  <maintainer email="maintainers@example.org">MH-SNN maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-gymnasium-pip</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
