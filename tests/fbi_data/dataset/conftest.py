"""Session fixtures for the dataset tests: a cached zarr 2.x interpreter."""

from __future__ import annotations

import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

#: The zarr 2 release line checked for compatibility (diffusion_policy / DP3 pin 2.x).
ZARR2_SPEC = "zarr==2.18.*"
ZARR2_VENV = (
    Path.home() / ".cache" / "fbi_toolkit"
    / f"zarr2-venv-2.18-py{sys.version_info.major}.{sys.version_info.minor}"
)


def _build_venv(target: Path) -> str | None:
    """Create the venv at ``target`` (atomically); return an error text or None."""
    tmp = target.with_name(f"{target.name}.{uuid.uuid4().hex}.partial")
    try:
        subprocess.run([sys.executable, "-m", "venv", str(tmp)], check=True, capture_output=True, timeout=300)
        pip = subprocess.run(
            [str(tmp / "bin" / "python"), "-m", "pip", "install", "--disable-pip-version-check", "-q",
             ZARR2_SPEC, "numcodecs", "numpy"],
            capture_output=True, text=True, timeout=600,
        )
        if pip.returncode != 0:
            return pip.stdout[-2000:] + pip.stderr[-2000:]
        (tmp / "FBI_READY").write_text(ZARR2_SPEC)
        try:
            tmp.rename(target)
        except OSError:  # another process finished first
            pass
        return None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


@pytest.fixture(scope="session")
def zarr2_python() -> str:
    """Path of a Python interpreter with zarr 2.18, numcodecs and numpy (cached venv)."""
    if not (ZARR2_VENV / "FBI_READY").is_file():
        ZARR2_VENV.parent.mkdir(parents=True, exist_ok=True)
        error = _build_venv(ZARR2_VENV)
        if error is not None:
            unreachable = any(s in error for s in ("NewConnectionError", "Network is unreachable",
                                                   "Temporary failure in name resolution", "ConnectionError"))
            if unreachable:
                pytest.skip(f"pip could not reach the package registry to install {ZARR2_SPEC}: {error[-300:]}")
            pytest.fail(f"installing {ZARR2_SPEC} into a venv failed:\n{error}")
    return str(ZARR2_VENV / "bin" / "python")
