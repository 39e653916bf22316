"""Declarative layout specs: regions (rectangles on a link face) and keypoint grids on them.

A spec file (``keypoint_layouts/specs/<name>.spec.json``)::

    {"name": "shadow_456", "hand": "shadow", "min_spacing": 0.003,
     "regions": "shadow_regions.json"            # or an inline list, see RegionSpec
     "grids": [{"region": "ff_distal", "rows": 4, "cols": 3, "margin": [0.002, 0.003]}, ...]}

A region is a rectangle ``u_range x v_range`` in the plane spanned by two link-frame axes
(``u_axis`` across the link, ``v_axis`` along it); ``side`` is the link-frame axis that points
out of the palm side (e.g. ``"-y"`` on the Shadow fingers). Grid points are laid in the
rectangle and projected along ``-side`` onto the link surface. Region-local coordinates ``uv``
have their origin at the rectangle's lower-left corner ``(u_range[0], v_range[0])``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from fbi_data.output import plain_name

AXES = {"x": 0, "y": 1, "z": 2}


def axis_vector(name, field_name: str = "axis") -> np.ndarray:
    """Unit vector of a signed axis name such as ``"-y"``, or of an explicit [x, y, z] direction."""
    if isinstance(name, (list, tuple)):
        v = np.asarray(name, dtype=np.float64)
        if v.shape != (3,) or np.linalg.norm(v) < 1e-9:
            raise ValueError(f"field {field_name!r}: {name!r} is not a non-zero 3-vector")
        return v / np.linalg.norm(v)
    sign = -1.0 if name.startswith("-") else 1.0
    key = name.lstrip("+-")
    if key not in AXES:
        raise ValueError(f"field {field_name!r}: {name!r} is not one of x, y, z, -x, -y, -z or a 3-vector")
    v = np.zeros(3)
    v[AXES[key]] = sign
    return v


@dataclass
class RegionSpec:
    """One region: a rectangle on a link face (see module docstring). Ranges in m, link frame."""

    id: int
    name: str
    link: str
    side: str | list[float]
    u_axis: str | list[float]
    v_axis: str | list[float]
    u_range: list[float] | None = None  # default: the link surface's extent along u_axis
    v_range: list[float] | None = None

    def __post_init__(self):
        s, u, v = (axis_vector(a, f"region {self.name}: {f}") for a, f in ((self.side, "side"), (self.u_axis, "u_axis"), (self.v_axis, "v_axis")))
        if max(abs(u @ v), abs(u @ s), abs(v @ s)) > 1e-6:
            raise ValueError(f"region {self.name!r}: side, u_axis and v_axis must be mutually perpendicular")
        for f in ("u_range", "v_range"):
            r = getattr(self, f)
            if r is not None and not (len(r) == 2 and r[0] < r[1]):
                raise ValueError(f"region {self.name!r}: field {f!r} must be [lo, hi] with lo < hi, got {r}")

    @property
    def frame(self) -> np.ndarray:
        """(3, 3) rows u, v, side as link-frame unit vectors."""
        return np.stack([axis_vector(self.u_axis), axis_vector(self.v_axis), axis_vector(self.side)])


@dataclass
class GridSpec:
    """A rows x cols grid in one region; margins (m) keep points off the region's border.

    remove: [[row, col], ...] grid points left out; add_uv: [[u, v], ...] extra points in
    region-local coordinates (what the editor writes when you click).
    """

    region: str
    rows: int
    cols: int
    margin: list[float] = field(default_factory=lambda: [0.0, 0.0])
    remove: list[list[int]] = field(default_factory=list)
    add_uv: list[list[float]] = field(default_factory=list)

    def __post_init__(self):
        if isinstance(self.margin, (int, float)):
            self.margin = [float(self.margin), float(self.margin)]
        if not (isinstance(self.rows, int) and isinstance(self.cols, int) and self.rows >= 0 and self.cols >= 0):
            raise ValueError(f"grid {self.region!r}: fields 'rows' and 'cols' must be non-negative integers")
        if len(self.margin) != 2 or min(self.margin) < 0:
            raise ValueError(f"grid {self.region!r}: field 'margin' must be one or two non-negative numbers (m)")
        for rc in self.remove:
            if not (len(rc) == 2 and 0 <= rc[0] < self.rows and 0 <= rc[1] < self.cols):
                raise ValueError(f"grid {self.region!r}: field 'remove' entry {rc} is outside the {self.rows}x{self.cols} grid")

    @property
    def count(self) -> int:
        return self.rows * self.cols - len({tuple(rc) for rc in self.remove}) + len(self.add_uv)


@dataclass
class LayoutSpec:
    """A whole layout spec: hand, regions, grids, the stated minimum keypoint spacing (m)."""

    name: str
    hand: str
    regions: list[RegionSpec]
    grids: list[GridSpec]
    min_spacing: float = 0.002
    description: str = ""
    regions_file: str | None = None  # where regions came from, kept so save() writes it back

    def __post_init__(self):
        plain_name(self.name, "spec field 'name'")  # it names the layout file written into keypoint_layouts/
        if self.min_spacing < 0:
            raise ValueError(f"spec {self.name!r}: field 'min_spacing' must be >= 0")
        names = [r.name for r in self.regions]
        ids = [r.id for r in self.regions]
        if len(set(names)) != len(names) or len(set(ids)) != len(ids):
            raise ValueError(f"spec {self.name!r}: region names and ids must be unique")
        grid_regions = [g.region for g in self.grids]
        if len(set(grid_regions)) != len(grid_regions):
            raise ValueError(f"spec {self.name!r}: one grid per region (a region appears twice in 'grids')")
        for g in self.grids:
            if g.region not in names:
                raise ValueError(f"spec {self.name!r}: grid refers to unknown region {g.region!r}")

    def region(self, name: str) -> RegionSpec:
        return next(r for r in self.regions if r.name == name)

    def grid(self, region: str) -> GridSpec:
        return next(g for g in self.grids if g.region == region)

    @property
    def count(self) -> int:
        return sum(g.count for g in self.grids)

    def to_json(self, inline_regions: bool = False) -> dict:
        """The spec document; regions inline when asked (layout files embed a self-contained spec)."""
        doc = {"name": self.name, "hand": self.hand, "min_spacing": self.min_spacing}
        if self.description:
            doc["description"] = self.description
        doc["regions"] = (None if inline_regions else self.regions_file) or [_clean(asdict(r)) for r in self.regions]
        doc["grids"] = [_clean(asdict(g)) for g in self.grids]
        return doc


def _clean(d: dict) -> dict:
    return {k: v for k, v in d.items() if v is not None and v != []}


def spec_from_json(doc: dict, base_dir: Path | None = None, source: str = "<spec>") -> LayoutSpec:
    """Parse a spec document; ``regions`` may name a JSON file relative to ``base_dir``."""
    try:
        regions_doc = doc["regions"]
        regions_file = None
        if isinstance(regions_doc, str):
            regions_file = regions_doc
            rpath = Path(base_dir or ".") / regions_doc
            if not rpath.exists():
                raise ValueError(f"regions file {rpath} not found")
            regions_doc = json.loads(rpath.read_text())["regions"]
        regions = [RegionSpec(**r) for r in regions_doc]
        grids = [GridSpec(**g) for g in doc["grids"]]
        return LayoutSpec(
            name=doc["name"],
            hand=doc["hand"],
            regions=regions,
            grids=grids,
            min_spacing=float(doc.get("min_spacing", 0.002)),
            description=doc.get("description", ""),
            regions_file=regions_file,
        )
    except KeyError as exc:
        raise ValueError(f"{source}: missing field {exc.args[0]!r}") from None
    except TypeError as exc:  # unknown / missing dataclass fields
        raise ValueError(f"{source}: {exc}") from None
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}") from None


def load_spec(path: str | Path) -> LayoutSpec:
    """Load a spec file (``*.spec.json``)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: spec file not found")
    return spec_from_json(json.loads(path.read_text()), base_dir=path.parent, source=str(path))
