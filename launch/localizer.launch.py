"""Launch the semcond localizer node (real ROS 2 installs: needs launch and launch_ros).

    ros2 launch semcond_ros localizer.launch.py map:=/path/to/map image:=/camera/image_raw \
        camera_info:=/camera/camera_info

Parameters come from ``config/localizer.yaml`` (installed in the package share), then the launch
arguments below override ``map``, ``device`` and ``qos``.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description() -> LaunchDescription:
    params_file = os.path.join(get_package_share_directory("semcond_ros"), "config", "localizer.yaml")
    args = [
        DeclareLaunchArgument("map", description="map bundle directory (semcond map build)"),
        DeclareLaunchArgument("image", default_value="image", description="sensor_msgs/Image topic"),
        DeclareLaunchArgument("camera_info", default_value="camera_info", description="sensor_msgs/CameraInfo topic"),
        DeclareLaunchArgument("device", default_value="auto", description="cpu | cuda | auto"),
        DeclareLaunchArgument("qos", default_value="sensor_data", description="sensor_data | reliable"),
        DeclareLaunchArgument("namespace", default_value="", description="node namespace"),
    ]
    node = Node(
        package="semcond_ros",
        executable="localizer",
        name="localizer",
        namespace=LaunchConfiguration("namespace"),
        output="screen",
        parameters=[params_file, {
            "map": LaunchConfiguration("map"),
            "device": LaunchConfiguration("device"),
            "qos": LaunchConfiguration("qos"),
        }],
        remappings=[("image", LaunchConfiguration("image")), ("camera_info", LaunchConfiguration("camera_info"))],
    )
    return LaunchDescription([*args, node])
