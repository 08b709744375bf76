"""stereo_node with a namespace and a parameter file.

    ros2 launch casstereo_ros stereo.launch.py namespace:=stereo params_file:=my.yaml

The node's inputs and outputs are relative names, so they land in the namespace:
<namespace>/left/image_rect, <namespace>/disparity, ...
"""
from pathlib import Path

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description() -> LaunchDescription:
    default_params = Path(get_package_share_directory('casstereo_ros')) / 'config' / 'stereo_node.yaml'
    return LaunchDescription([
        DeclareLaunchArgument('namespace', default_value='',
                              description='namespace of the node and its topics'),
        DeclareLaunchArgument('params_file', default_value=str(default_params),
                              description='ROS 2 parameter file (stereo_node: ros__parameters: ...)'),
        Node(package='casstereo_ros', executable='stereo_node', name='stereo_node',
             namespace=LaunchConfiguration('namespace'),
             parameters=[LaunchConfiguration('params_file')], output='screen', emulate_tty=True),
    ])
