"""Start the EMS graph on a full ROS 2 install: `ros2 launch ems_bringup ems.launch.py params:=FILE`.

(launch/launch_ros are not on PyPI; on pip-installed machines `ems run --mode graph` starts the
same four executables with the same params file.)
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

NODES = (
    ("ems_forecaster", "forecaster_node"),
    ("ems_optimizer", "optimizer_node"),
    ("ems_metrics", "metrics_node"),
    ("ems_sim", "community_node"),
)


def generate_launch_description():
    default = os.path.join(get_package_share_directory("ems_bringup"), "config", "params.yaml")
    params = LaunchConfiguration("params")
    return LaunchDescription(
        [DeclareLaunchArgument("params", default_value=default, description="params YAML of the run")]
        + [Node(package=p, executable=e, parameters=[params, {"use_sim_time": True}], output="screen")
           for p, e in NODES]
    )
