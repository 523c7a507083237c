<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>nr_reloc</name>
  <version>0.1.0</version>
  <description>Camera relocalization in dynamic indoor scenes by neural routing through space partitions (Dong et al., CVPR 2021): library, CLI and ROS 2 node.</description>
  <maintainer email="maintainers@nr-reloc.dev">nr_reloc maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- ROS packages the node, the launch file and the bag tools use. tf2_ros is optional at run
       time (without it the node publishes no TF and says so once), declared for full installs. -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>tf2_ros</exec_depend>
  <exec_depend>nr_reloc_msgs</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <!-- Python libraries with rosdep keys; torch, open3d, kiss-icp, mcap, mcap-ros2-support and
       rosbags have none and come from requirements.txt (pip), as the README says. -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-psutil</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
