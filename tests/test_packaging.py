"""The wheel holds the whole package: every module of the source tree, under its installed name."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Source folder -> installed package (setup.py's mapping).
FOLDERS = {"torch_gtddp": "torch_gtddp", "models": "torch_gtddp/models", "training": "torch_gtddp/training"}


def test_the_wheel_holds_every_module_under_the_torch_gtddp_namespace(tmp_path):
    had_build = (ROOT / "build").exists()  # setuptools builds in the tree; leave it as it was
    done = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp_path),
         str(ROOT)], capture_output=True, text=True, timeout=300,
    )
    if not had_build:
        shutil.rmtree(ROOT / "build", ignore_errors=True)
    assert done.returncode == 0, done.stderr
    (wheel,) = tmp_path.glob("torch_gtddp-*.whl")
    shipped = {n for n in zipfile.ZipFile(wheel).namelist() if n.endswith(".py")}
    expected = {
        f"{package}/{path.relative_to(ROOT / folder).as_posix()}"
        for folder, package in FOLDERS.items()
        for path in (ROOT / folder).rglob("*.py")
        if "__pycache__" not in path.parts
    }
    assert len(expected) > 60
    assert expected - shipped == set()
    assert not any(n.startswith(("models/", "training/")) for n in shipped)  # no top-level names
