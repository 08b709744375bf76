<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>casstereo_ros</name>
  <version>0.1.0</version>
  <description>
    Learned stereo matching for ROS 2: a cascade cost-volume network
    (pure Python/PyTorch library casstereo_core) and a thin rclpy adapter
    (casstereo_ros) that turns rectified stereo pairs into disparity images.
  </description>
  <maintainer email="casstereo@example.com">casstereo developers</maintainer>
  <license>Apache-2.0</license>

  <!-- ROS 2 packages used by the adapter. -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>stereo_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <!-- launch/stereo.launch.py -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>

  <!-- Python libraries, by rosdep key (rosdistro rosdep/python.yaml). -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-torch</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-skimage</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>
  <!-- Not (yet) defined in rosdistro: install with pip, or pass
       skip-keys for these two to rosdep install (see README.md). -->
  <exec_depend>python3-safetensors-pip</exec_depend>
  <exec_depend>python3-mcap-pip</exec_depend>
  <!-- The onnxruntime / openvino backends and `casstereo export`; the torch backend needs
       none of them. Not in rosdistro either: pip, or skip-keys (README.md). -->
  <exec_depend>python3-onnx-pip</exec_depend>
  <exec_depend>python3-onnxruntime-pip</exec_depend>
  <exec_depend>python3-openvino-pip</exec_depend>
  <!-- `casstereo quantize` only (running an int8 graph needs openvino alone). -->
  <exec_depend>python3-nncf-pip</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
