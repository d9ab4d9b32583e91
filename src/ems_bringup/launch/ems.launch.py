"""Start the EMS graph on a full ROS 2 install:
`ros2 launch ems_bringup ems.launch.py params:=FILE`.

The same four executables as `ems run --mode graph` (launch/launch_ros are not on PyPI, so on
pip-installed machines `ems run` starts them itself). The community records the run's bag to
``bag:=DIR`` (default ``ems_bag`` in the working directory; empty: none), and when it finishes
the whole launch shuts down, as `ems run` does.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, RegisterEventHandler
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

PLANNERS = (
    ("ems_forecaster", "forecaster_node"),
    ("ems_optimizer", "optimizer_node"),
    ("ems_metrics", "metrics_node"),
)


def generate_launch_description():
    """The four nodes of the graph, and a shutdown of the launch when the community exits."""
    default = os.path.join(get_package_share_directory("ems_bringup"), "config", "params.yaml")
    params = LaunchConfiguration("params")
    common = [params, {"use_sim_time": True}]
    remap = [("/clock", "clock")]  # the sim clock lives in the launch namespace too
    planners = [
        Node(package=p, executable=e, parameters=common, remappings=remap, output="screen")
        for p, e in PLANNERS
    ]
    community = Node(
        package="ems_sim",
        executable="community_node",
        output="screen",
        remappings=remap,
        parameters=[*common, {"bag_path": LaunchConfiguration("bag")}],
    )
    return LaunchDescription(
        [
            DeclareLaunchArgument(
                "params", default_value=default, description="params YAML of the run"
            ),
            DeclareLaunchArgument(
                "bag", default_value="ems_bag", description="bag folder the community records"
            ),
            *planners,
            community,
            RegisterEventHandler(
                OnProcessExit(
                    target_action=community,
                    on_exit=[EmitEvent(event=Shutdown(reason="the community finished"))],
                )
            ),
        ]
    )
