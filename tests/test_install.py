"""The colcon install is what `ros2 run` and `ros2 launch` expect."""

import os
import pathlib
import py_compile
import subprocess

import pytest
from ament_index_python.packages import get_package_prefix, get_package_share_directory

EXECUTABLES = [
    ("ems_sim", "community_node"),
    ("ems_forecaster", "forecaster_node"),
    ("ems_optimizer", "optimizer_node"),
    ("ems_metrics", "metrics_node"),
    ("ems_bringup", "ems"),
    ("ems_bringup", "live_view_node"),
    ("ems_sim", "bag_player"),
    ("ems_gateway", "gateway_node"),
    ("ems_gateway", "sim_device"),
]


@pytest.mark.parametrize("package,name", EXECUTABLES)
def test_executables_where_ros2_run_looks(package, name):
    exe = pathlib.Path(get_package_prefix(package)) / "lib" / package / name
    assert exe.is_file() and os.access(exe, os.X_OK)


def test_ems_msgs_interfaces_are_registered():
    share = pathlib.Path(get_package_share_directory("ems_msgs"))
    assert {p.name for p in (share / "msg").glob("*.msg")} >= {
        "CommunityObservation.msg",
        "ScenarioForecast.msg",
        "BatteryPlan.msg",
        "MetricsReport.msg",
        "GatewayEvent.msg",
    }


def test_params_and_launch_file_are_installed():
    share = pathlib.Path(get_package_share_directory("ems_bringup"))
    assert (share / "config" / "params.yaml").is_file()
    py_compile.compile(
        str(share / "launch" / "ems.launch.py"), doraise=True
    )  # launch is not on PyPI


def test_node_rejects_a_broken_params_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text('/**:\n  ros__parameters:\n    phase: "9"\n')
    exe = pathlib.Path(get_package_prefix("ems_sim")) / "lib" / "ems_sim" / "community_node"
    proc = subprocess.run(
        [str(exe), "--ros-args", "--params-file", str(bad)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode != 0 and "phase: unknown CityLearn 2022 phase '9'" in proc.stderr
