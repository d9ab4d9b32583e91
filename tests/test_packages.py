"""Every ament package's package.xml lists what its Python code imports (the ROS packages by name,
third-party Python packages by their rosdep key), so rosdep and colcon on a full ROS install get
the same dependencies as scripts/setup.sh does from PyPI."""

import ast
import pathlib
import sys
import xml.etree.ElementTree as ET

import pytest

SRC = pathlib.Path(__file__).resolve().parents[1] / "src"
ROS = {
    "rclpy",
    "rosgraph_msgs",
    "lifecycle_msgs",
    "rcl_interfaces",
    "builtin_interfaces",
    "ament_index_python",
    "launch",
    "launch_ros",
}
PYTHON = {  # import name -> rosdep key
    "numpy": "python3-numpy",
    "pandas": "python3-pandas",
    "yaml": "python3-yaml",
    "scipy": "python3-scipy",
    "matplotlib": "python3-matplotlib",
    "tqdm": "python3-tqdm",
    "dask": "python3-dask",
    "distributed": "python3-dask",
    "lightgbm": "python3-lightgbm-pip",
    "casadi": "python3-casadi-pip",
    "numba": "python3-numba",
    "mcap": "python3-mcap-pip",
    "rosbags": "python3-rosbags-pip",
    "pymodbus": "python3-pymodbus",
    "sunspec2": "python3-pysunspec2-pip",
    "foxglove": "python3-foxglove-sdk-pip",
    "websocket": "python3-websocket",
    "requests": "python3-requests",
    "entsoe": "python3-entsoe-py-pip",
    "pyarrow": "python3-pyarrow",
    "setuptools": None,
}
PACKAGES = sorted(
    p.name for p in SRC.iterdir() if (p / "package.xml").exists() and (p / p.name).is_dir()
)


def imports(package: str) -> set[str]:
    names = set()
    for path in [
        *(SRC / package / package).rglob("*.py"),
        *(SRC / package / "launch").glob("*.py"),
    ]:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split(".")[0])
    return names - set(sys.stdlib_module_names) - {package, "__future__"}


def declared(package: str) -> set[str]:
    root = ET.parse(SRC / package / "package.xml").getroot()
    return {e.text.strip() for e in root if e.tag in ("depend", "exec_depend", "build_depend")}


@pytest.mark.parametrize("package", PACKAGES)
def test_package_xml_lists_every_import(package):
    missing = []
    for name in sorted(imports(package)):
        if name in ROS or name.startswith("ems_"):
            key = name
        else:
            assert name in PYTHON, (
                f"{package} imports {name}: add its rosdep key to this test's PYTHON map"
            )
            key = PYTHON[name]
        if key and key not in declared(package):
            missing.append(key)
    assert not missing, f"src/{package}/package.xml lacks <exec_depend> for {missing}"
