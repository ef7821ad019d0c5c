<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>snn_mh_launch</name>
  <version>0.1.0</version>
  <description>The front door: train, evaluate and deploy graphs started and watched as processes (what make train / evaluate / deploy run), and the launch files of the same graphs.</description>
  <maintainer email="maintainers@example.org">MH-SNN maintainers</maintainer>
  <license>Apache-2.0</license>

  <depend>rclpy</depend>
  <depend>snn_mh_core</depend>
  <depend>snn_mh_contract</depend>
  <exec_depend>gym_bridge</exec_depend>
  <exec_depend>mh_sampler</exec_depend>
  <exec_depend>rig_emulator</exec_depend>
  <exec_depend>snn_mh_bag</exec_depend>
  <exec_depend>snn_policy</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
