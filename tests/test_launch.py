"""The launch file for full ROS 2 installs. launch/launch_ros are not on PyPI, so it cannot run
here: this test executes it against recording stand-ins of the launch API and checks what it
declares (the four executables, the bag, the shutdown when the community exits)."""

import importlib.util
import pathlib
import sys
import types

LAUNCH = pathlib.Path(__file__).resolve().parents[1] / "src/ems_bringup/launch/ems.launch.py"


class Recorded:
    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs


def stand_ins(monkeypatch):
    names = {
        "launch": ["LaunchDescription"],
        "launch.actions": ["DeclareLaunchArgument", "EmitEvent", "RegisterEventHandler"],
        "launch.event_handlers": ["OnProcessExit"],
        "launch.events": ["Shutdown"],
        "launch.substitutions": ["LaunchConfiguration"],
        "launch_ros": [],
        "launch_ros.actions": ["Node"],
    }
    for module, classes in names.items():
        mod = types.ModuleType(module)
        for cls in classes:
            setattr(mod, cls, type(cls, (Recorded,), {}))
        monkeypatch.setitem(sys.modules, module, mod)


def test_the_launch_file_records_a_bag_and_shuts_down_with_the_community(monkeypatch):
    stand_ins(monkeypatch)
    spec = importlib.util.spec_from_file_location("ems_launch", LAUNCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    (actions,) = module.generate_launch_description().args
    nodes = [a for a in actions if type(a).__name__ == "Node"]
    assert sorted(n.kwargs["executable"] for n in nodes) == [
        "community_node",
        "forecaster_node",
        "metrics_node",
        "optimizer_node",
    ]
    community = next(n for n in nodes if n.kwargs["executable"] == "community_node")
    assert any(isinstance(p, dict) and "bag_path" in p for p in community.kwargs["parameters"])
    (handler,) = [a for a in actions if type(a).__name__ == "RegisterEventHandler"]
    (on_exit,) = handler.args
    assert on_exit.kwargs["target_action"] is community
    (emit,) = on_exit.kwargs["on_exit"]
    assert type(emit.kwargs["event"]).__name__ == "Shutdown"
    assert all(("/clock", "clock") in n.kwargs["remappings"] for n in nodes)
