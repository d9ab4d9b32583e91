"""Test set-up: import the packages from src/ (the colcon install serves the node processes)."""
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
for pkg in sorted((ROOT / "src").iterdir()):
    if (pkg / pkg.name / "__init__.py").exists():
        sys.path.insert(0, str(pkg))
