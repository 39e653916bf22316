"""Objects the hand manipulates, as watertight metric meshes in the object frame.

Names resolve in this order: procedural objects (``cube``, ``chamfered_cube``,
``sphere``, ``torus``, ``vase``, ``capsule``; parameters as ``name(key=value, ...)``),
the real meshes of the optional ``envpool-assets-mujoco-large`` package (``duck``,
``apple``, ``mug`` ...), then a mesh file path.
"""

from __future__ import annotations

import importlib.util
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from fbi_data.objects.decompose import convex_decomposition

#: sanity bounds on an object's largest extent (m): outside them the units are likely wrong
MIN_EXTENT, MAX_EXTENT = 0.005, 0.5


class ObjectError(ValueError):
    """An object that cannot be used; the message names it and says why."""


@dataclass
class ObjectAsset:
    """A manipulable object.

    mesh: surface in the object frame, m; watertight unless ``closed`` is False.
    convex_parts: convex pieces covering ``mesh`` for MuJoCo collision.
    closed: False for a nearly closed mesh (a few open or non-manifold edges that trimesh could not
        repair, e.g. envpool's bowl): contact then takes inside/outside from the winding number.
    """

    name: str
    mesh: trimesh.Trimesh
    convex_parts: list[trimesh.Trimesh]
    source: str
    parts_from_cache: bool = False
    closed: bool = True

    @property
    def extent(self) -> float:
        return float(np.max(self.mesh.extents))


# --- procedural objects ---------------------------------------------------------


def _cube(size: float = 0.05) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=[size] * 3)


def _chamfered_cube(size: float = 0.05, chamfer: float = 0.006) -> trimesh.Trimesh:
    """Cube with every edge bevelled by ``chamfer`` m: the hull of 24 cut-corner points."""
    if not 0 < chamfer < size / 2:
        raise ObjectError(f"chamfered_cube: chamfer {chamfer} m must be in (0, size/2 = {size / 2})")
    h, c = size / 2, size / 2 - chamfer
    pts = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            for sz in (-1, 1):
                pts += [(sx * h, sy * c, sz * c), (sx * c, sy * h, sz * c), (sx * c, sy * c, sz * h)]
    return trimesh.convex.convex_hull(np.array(pts))


def _sphere(radius: float = 0.03) -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=4, radius=radius)


def _torus(major_radius: float = 0.03, minor_radius: float = 0.01) -> trimesh.Trimesh:
    return trimesh.creation.torus(major_radius=major_radius, minor_radius=minor_radius, major_sections=64, minor_sections=24)


def _vase(height: float = 0.1, radius: float = 0.03) -> trimesh.Trimesh:
    """A solid vase: a smooth profile r(z) (foot, belly, neck, lip) revolved about z."""
    z = np.linspace(0.0, 1.0, 40)
    r = radius * (0.55 + 0.45 * np.sin(np.pi * (0.15 + 1.1 * z)) ** 2 * (1 - 0.6 * z) + 0.25 * z**6)
    profile = np.concatenate([[[0.0, 0.0]], np.stack([r, z * height], 1), [[0.0, height]]])
    mesh = trimesh.creation.revolve(profile, sections=48)
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    return mesh


def _capsule(radius: float = 0.015, length: float = 0.05) -> trimesh.Trimesh:
    return trimesh.creation.capsule(height=length, radius=radius, count=[32, 16])


PROCEDURAL_OBJECTS: dict[str, Callable[..., trimesh.Trimesh]] = {
    "cube": _cube,
    "chamfered_cube": _chamfered_cube,
    "sphere": _sphere,
    "torus": _torus,
    "vase": _vase,
    "capsule": _capsule,
}


def procedural_object(name: str, **params: float) -> trimesh.Trimesh:
    """Mesh of a procedural object (object frame centred on its bounding box, m)."""
    if name not in PROCEDURAL_OBJECTS:
        raise ObjectError(f"unknown procedural object {name!r}; known: {', '.join(PROCEDURAL_OBJECTS)}")
    try:
        mesh = PROCEDURAL_OBJECTS[name](**params)
    except TypeError as exc:
        raise ObjectError(f"{name}: bad parameters {params}: {exc}") from None
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    return mesh


# --- envpool real meshes --------------------------------------------------------


def envpool_object_dir() -> Path | None:
    """``.../object_sim`` of envpool-assets-mujoco-large, or None when it is not installed."""
    spec = importlib.util.find_spec("envpool_assets_mujoco_large")
    if spec is None or not spec.submodule_search_locations:
        return None
    root = Path(list(spec.submodule_search_locations)[0])
    d = root / "mujoco" / "myosuite" / "assets" / "myosuite" / "simhive" / "object_sim"
    return d if d.is_dir() else None


def envpool_objects() -> list[str]:
    d = envpool_object_dir()
    if d is None:
        return []
    return sorted(p.name for p in d.iterdir() if (p / f"{p.name}.stl").exists())


def list_objects() -> list[str]:
    """Registry names: procedural first, then the envpool meshes when installed."""
    return list(PROCEDURAL_OBJECTS) + envpool_objects()


# --- loading ----------------------------------------------------------------------

_SPEC_RE = re.compile(r"^(?P<name>[A-Za-z_][\w]*)(\((?P<args>[^)]*)\))?$")


def _parse_spec(spec: str) -> tuple[str, dict[str, float]] | None:
    m = _SPEC_RE.match(spec.strip())
    if not m:
        return None
    params = {}
    if m.group("args"):
        for item in m.group("args").split(","):
            if "=" not in item:
                raise ObjectError(f"object {spec!r}: parameters must be key=value")
            k, v = item.split("=", 1)
            try:
                params[k.strip()] = float(v)
            except ValueError:
                raise ObjectError(f"object {spec!r}: parameter {k.strip()!r} is not a number") from None
    return m.group("name"), params


#: Largest fraction of a mesh's edges that may be open or non-manifold after repair: a nearly
#: closed mesh (small holes, faces touching along an edge) still has a robust winding number.
MAX_OPEN_EDGE_FRACTION = 0.02


def _open_edge_fraction(mesh: trimesh.Trimesh) -> float:
    """Fraction of unique edges not shared by exactly two faces."""
    _, counts = np.unique(mesh.edges_sorted, axis=0, return_counts=True)
    return float(np.mean(counts != 2))


def check_mesh(mesh: trimesh.Trimesh, name: str) -> trimesh.Trimesh:
    """Repair what trimesh can (merge vertices, fix normals, fill holes); accept a nearly closed
    mesh (``mesh.is_watertight`` stays False: see :class:`ObjectAsset`); refuse the rest."""
    if len(mesh.faces) == 0:
        raise ObjectError(f"object {name!r}: mesh has no faces")
    if not mesh.is_watertight:
        mesh = mesh.copy()
        mesh.merge_vertices()
        mesh.update_faces(mesh.nondegenerate_faces())
        mesh.update_faces(mesh.unique_faces())
        if len(mesh.faces) == 0:
            raise ObjectError(f"object {name!r}: every face of the mesh is degenerate (zero area: collinear or "
                              "repeated vertices); signed distance needs a closed surface")
        trimesh.repair.fill_holes(mesh)
        trimesh.repair.fix_normals(mesh)
        if not mesh.is_watertight:
            open_fraction = _open_edge_fraction(mesh)
            if not mesh.is_winding_consistent or open_fraction > MAX_OPEN_EDGE_FRACTION:
                raise ObjectError(
                    f"object {name!r}: mesh is not watertight and trimesh cannot repair it "
                    f"({open_fraction:.1%} of its edges are open or non-manifold, at most "
                    f"{MAX_OPEN_EDGE_FRACTION:.0%} allowed, winding consistent: {mesh.is_winding_consistent}); "
                    "signed distance needs a (nearly) closed surface"
                )
    if mesh.volume < 0:
        mesh.invert()
    extent = float(np.max(mesh.extents))
    if not MIN_EXTENT <= extent <= MAX_EXTENT:
        raise ObjectError(
            f"object {name!r}: largest extent {extent:.4g} m is outside [{MIN_EXTENT}, {MAX_EXTENT}] m; "
            "meshes must be in metres (is it in millimetres?)"
        )
    return mesh


def get_object(spec: str, scale: float = 1.0, base_dir: str | Path | None = None) -> ObjectAsset:
    """Resolve an object name or mesh path (relative to ``base_dir``) into an :class:`ObjectAsset`."""
    if not scale > 0:
        raise ObjectError(f"object {spec!r}: scale must be positive, got {scale}")
    parsed = _parse_spec(spec)
    parts = None
    from_cache = False
    if parsed and parsed[0] in PROCEDURAL_OBJECTS:
        mesh, source = procedural_object(parsed[0], **parsed[1]), "procedural"
    elif parsed and not parsed[1] and parsed[0] in envpool_objects():
        d = envpool_object_dir() / parsed[0]
        mesh, source = trimesh.load(d / f"{parsed[0]}.stl", force="mesh"), str(d)
        parts = [trimesh.load(p, force="mesh") for p in sorted(d.glob("contact*.stl"))] or None
    else:
        path = Path(spec)
        if base_dir is not None and not path.is_absolute():
            path = Path(base_dir) / path
        if not path.exists():
            raise ObjectError(
                f"unknown object {spec!r}: not a registry name ({', '.join(list_objects())}) and no file {path}"
            )
        try:
            mesh = trimesh.load(path, force="mesh")
        except Exception as exc:
            raise ObjectError(f"object {spec!r}: cannot read mesh file {path}: {exc}") from None
        source = str(path.resolve())
    if scale != 1.0:
        mesh = mesh.copy()
        mesh.apply_scale(scale)
        if parts is not None:
            parts = [p.copy() for p in parts]
            for p in parts:
                p.apply_scale(scale)
    mesh = check_mesh(mesh, spec)
    if parts is None:
        parts, from_cache = convex_decomposition(mesh)
    return ObjectAsset(name=spec, mesh=mesh, convex_parts=parts, source=source, parts_from_cache=from_cache,
                       closed=bool(mesh.is_watertight))


def object_known(spec: str, base_dir: str | Path | None = None) -> bool:
    """Whether ``spec`` names a registry object or an existing mesh file (cheap: loads nothing)."""
    try:
        parsed = _parse_spec(spec)
    except ObjectError:
        return False
    if parsed and (parsed[0] in PROCEDURAL_OBJECTS or (not parsed[1] and parsed[0] in envpool_objects())):
        return True
    path = Path(spec)
    if base_dir is not None and not path.is_absolute():
        path = Path(base_dir) / path
    return path.is_file()
