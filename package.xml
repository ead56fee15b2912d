<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>hd2reg_ros</name>
  <version>0.1.0</version>
  <description>HD2Reg learned LiDAR point-cloud registration and odometry as a ROS 2 node (pure PyTorch).</description>
  <maintainer email="maintainers@hd2reg-ros.dev">hd2reg_ros maintainers</maintainer>
  <license>MIT</license>

  <!-- ROS: the node, its messages, the launch file. -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>ament_index_python</exec_depend>

  <!-- Python libraries (rosdep keys). small_gicp and kiss-icp have no rosdep key, and Ubuntu 24.04's python3-pydantic is 1.x
       while the configuration schema needs 2.x: after `rosdep install`, `pip install -r requirements.txt` brings
       the pinned versions (README, "ROS 2"). -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-pydantic</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-threadpoolctl</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-torch</exec_depend>
  <exec_depend>python3-open3d-pip</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
