"""The wheel works without the source tree: built, installed into a fresh venv, it replays an example."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest
import zarr

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_wheel_ships_the_layouts_and_replays_from_a_fresh_venv(tmp_path):
    src = tmp_path / "src"
    shutil.copytree(REPO, src, symlinks=True, ignore=shutil.ignore_patterns(
        ".git", ".venv*", "out", "artifacts", "*.zarr", "__pycache__", "build", "dist", "*.egg-info", ".pytest_cache"))
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(tmp_path / "dist"),
                    f"{src}{os.sep}"], check=True, capture_output=True)
    wheel = next((tmp_path / "dist").glob("fbi_toolkit-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    shipped = sorted(p.name for p in (REPO / "keypoint_layouts").glob("*.json"))
    assert sorted(Path(n).name for n in names if n.startswith("fbi_data/keypoint_layouts/") and n.count("/") == 2) == shipped
    assert any(n.startswith("fbi_data/keypoint_layouts/specs/") for n in names)

    # A fresh venv with the wheel alone; its dependencies come from this venv's site-packages as a
    # plain path (a .pth line), so this checkout's editable install is not seen.
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    py = venv / "bin" / "python"
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          check=True, capture_output=True, text=True).stdout.strip()
    Path(site, "ci_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)], check=True, capture_output=True)
    work = tmp_path / "work"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    where = subprocess.run([str(py), "-c", "import fbi_data; print(fbi_data.__file__)"], cwd=work, env=env,
                           check=True, capture_output=True, text=True).stdout
    assert where.startswith(site), where
    out = work / "data.zarr"
    run = subprocess.run([str(venv / "bin" / "fbi-data"), "replay", "--traj", str(REPO / "examples" / "shadow_cube.h5"),
                          "--out", str(out), "--quiet"], cwd=work, env=env, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-2000:]
    root = zarr.open_group(str(out), mode="r")
    assert root.attrs["complete"] and root.attrs["layout_name"] == "shadow_456"
    assert root["data/tactile"].shape[1] == 456
