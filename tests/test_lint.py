"""Lint is part of the suite: ruff (ruff.toml: 99 columns, pyflakes, pycodestyle, import order,
pep257 docstrings on public functions) finds nothing, and the code is in ruff's format."""

import pathlib
import shutil
import subprocess

ROOT = pathlib.Path(__file__).resolve().parents[1]
TREES = ["src", "tests", "benchmarks", "scripts"]


def ruff(*args):
    exe = shutil.which("ruff")
    assert exe, "ruff is missing (scripts/setup.sh installs it from requirements.txt)"
    return subprocess.run([exe, *args, *TREES], cwd=ROOT, capture_output=True, text=True)


def test_ruff_finds_nothing():
    proc = ruff("check", "--no-cache", "--output-format", "concise")
    assert proc.returncode == 0, proc.stdout[-6000:]


def test_the_code_is_formatted():
    proc = ruff("format", "--check", "--no-cache")
    assert proc.returncode == 0, proc.stdout[-3000:]
