"""MuJoCo model files: where the installed assets are, and a stored ``model_xml`` made compilable here.

The hands, the scene builder, trajectory validation and replay all compile models; this module sits
below them all and imports none of them.
"""

from __future__ import annotations

import re
from pathlib import Path

import mujoco


def gymnasium_robotics_assets() -> Path:
    """Folder ``envs/assets`` of the installed gymnasium-robotics package."""
    import importlib.util

    spec = importlib.util.find_spec("gymnasium_robotics")
    if spec is None or not spec.submodule_search_locations:
        raise ModuleNotFoundError("gymnasium-robotics is not installed; it ships the Shadow Hand model")
    return Path(list(spec.submodule_search_locations)[0]) / "envs" / "assets"


def _asset_dirs() -> list[Path]:
    dirs = []
    try:
        root = gymnasium_robotics_assets()
        dirs += [root / "stls" / "hand", root / "textures"]
    except ModuleNotFoundError:
        pass
    dirs.append(Path(__file__).resolve().parent.parent / "hands" / "assets")
    return dirs


def resolve_model_xml(xml: str) -> tuple[str, dict[str, bytes]]:
    """A stored ``model_xml`` made compilable here: mesh and texture files missing at their
    recorded absolute path (a file written on another machine) are looked up by name in the
    installed hand assets and passed as MuJoCo assets. Returns ``(xml, assets)``."""
    paths = set(re.findall(r'file="([^"]+)"', xml))
    dirs = re.findall(r'(?:meshdir|texturedir)="([^"]*)"', xml)
    if all(Path(p).is_file() or any((Path(d) / p).is_file() for d in dirs) for p in paths):
        return xml, {}
    fixed = re.sub(r'(meshdir|texturedir)="[^"]*"', "", xml)
    assets = {}
    for name in paths:
        base = Path(name).name
        for d in _asset_dirs():
            if (d / base).exists():
                assets[name] = (d / base).read_bytes()
                break
    return fixed, assets


def compile_model_xml(xml: str, where: str = "model_xml") -> mujoco.MjModel:
    """Compile a stored ``model_xml`` (see :func:`resolve_model_xml`); errors name ``where``."""
    fixed, assets = resolve_model_xml(xml)
    try:
        return mujoco.MjModel.from_xml_string(fixed, assets=assets or None)
    except ValueError as exc:
        raise ValueError(f"{where}: MuJoCo cannot compile the stored model: {exc}") from None
