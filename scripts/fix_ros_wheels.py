"""Rewrite the build-machine include paths hard-coded in the ROS 2 wheels' CMake exports.

The ``ros-jazzy-*`` wheels were built under ``/opt/python/cp311-cp311``; their exported CMake
targets name that prefix's Python and numpy include folders, and rosidl's generate step fails
("Imported target ... includes non-existent path") until they point at this venv's own.
Idempotent: a second run finds nothing to change.
"""

import pathlib
import sys
import sysconfig

import numpy

BUILD_PREFIX = "/opt/python/cp311-cp311"
REPLACEMENTS = {
    f"{BUILD_PREFIX}/lib/python3.11/site-packages/numpy/_core/include": numpy.get_include(),
    f"{BUILD_PREFIX}/include/python3.11": sysconfig.get_paths()["include"],
}


def main() -> int:
    """Rewrite the build prefix's include paths in every CMake file under the venv's share/."""
    share = pathlib.Path(sys.prefix) / "share"
    changed = 0
    for path in share.rglob("*.cmake"):
        text = path.read_text()
        if BUILD_PREFIX not in text:
            continue
        new = text
        for old, replacement in REPLACEMENTS.items():
            new = new.replace(old, replacement)
        if new != text:
            path.write_text(new)
            changed += 1
    print(f"fix_ros_wheels: rewrote include paths in {changed} CMake file(s) under {share}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
