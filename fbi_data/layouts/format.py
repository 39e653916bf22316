"""Keypoint layout files: the on-disk JSON format and the :class:`Layout` arrays replay uses.

A layout file (``keypoint_layouts/<name>.json``, format described in ``docs/layouts.md``)::

    {"format": "fbi-keypoint-layout", "version": 1, "name": ..., "hand": ...,
     "units": {"length": "m", "area": "m^2"}, "min_spacing": m,
     "regions": [{"id", "name", "link", "side", "u_axis", "v_axis", "u_range", "v_range"}],
     "spec": {...generating spec...},
     "keypoints": [{"id", "link", "pos", "normal", "area", "region", "uv"[, "face", "bary"]}],
     "hash": "<sha256>"}

``pos``/``normal`` are in the link (body) frame; ``uv`` are region-local 2D coordinates
(m, origin at the region's lower-left corner). MANO keypoints carry ``face`` and ``bary``
(barycentric coordinates on the MANO mesh) as well. A layout on a hand model file also records
``"hand_sha256"``, the file's sha256, and is matched to a hand by it (``Hand.identity``), not by how
the path is spelt. The hash is the sha256 of the canonical JSON of ``{"hand", "keypoints"}`` as
stored in the file, with ``"hand"`` the hand's identity (``sha256:<hex>`` for a file), and is what
datasets record.

A layout regenerated from its spec reproduces the stored file only to float noise (another numpy,
trimesh or BLAS moves a position by ~1e-8 m, which can flip the 7th decimal), so regeneration keeps
the stored file as the reference: :func:`matches_reference` compares within :data:`REGEN_TOL`, far
below the layout's own 0.2 mm on-surface tolerance, and a match adopts the stored values and hash.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

FORMAT_NAME = "fbi-keypoint-layout"
FORMAT_VERSION = 1
#: positions are written rounded to this many decimals of a metre (0.1 um) so hashes are stable
POS_DECIMALS = 7

#: per-field tolerances under which a regenerated layout is the stored one (float noise of another
#: numpy / trimesh / BLAS is ~1e-8 m; the on-surface tolerance of a layout is 2e-4 m)
REGEN_TOL = {"length_m": 1e-6, "unit": 1e-6, "area_rel": 1e-5}

#: folder of the layouts shipped with the toolkit: ``fbi_data/keypoint_layouts``, in the repository a
#: link to their home ``keypoint_layouts/`` at the top level, in a wheel the files themselves
LAYOUT_DIR = Path(__file__).resolve().parents[1] / "keypoint_layouts"
SPEC_DIR = LAYOUT_DIR / "specs"

_KP_REQUIRED = ("id", "link", "pos", "normal", "area", "region", "uv")


@dataclass
class Layout:
    """A keypoint layout as arrays (K keypoints on L links).

    link_names: (L,) link (MuJoCo body / MANO joint) names; kp_link indexes it.
    kp_link: (K,) int64 link index per keypoint.
    kp_pos_link: (K, 3) m, keypoint position in its link frame.
    kp_normal_link: (K, 3) unit outward surface normal in the link frame.
    kp_area: (K,) m^2, surface area the keypoint stands for (taxel area).
    kp_region: (K,) int64 region id (see ``regions``).
    kp_uv: (K, 2) m, region-local coordinates, origin at the region's lower-left corner.
    kp_id: (K,) int64 keypoint ids (unique; file order is the array order).
    kp_face: (K,) int64 MANO face id, -1 for rigid-link hands.
    kp_bary: (K, 3) barycentric coordinates on ``kp_face`` (zeros when kp_face is -1).
    """

    name: str
    hand: str
    link_names: list[str]
    kp_link: np.ndarray
    kp_pos_link: np.ndarray
    kp_normal_link: np.ndarray
    kp_area: np.ndarray
    kp_region: np.ndarray
    kp_uv: np.ndarray
    kp_id: np.ndarray
    kp_face: np.ndarray
    kp_bary: np.ndarray
    regions: list[dict] = field(default_factory=list)
    min_spacing: float = 0.0
    spec: dict = field(default_factory=dict)
    path: Path | None = None
    #: sha256 (hex) of the hand's model file when the hand is a file (``Hand.identity``), else None
    hand_sha256: str | None = None

    @property
    def num_keypoints(self) -> int:
        return len(self.kp_id)

    @property
    def hand_identity(self) -> str:
        """The hand as ``Hand.identity`` names it: the model file's ``sha256:<hex>``, else ``hand``."""
        return f"sha256:{self.hand_sha256}" if self.hand_sha256 else self.hand

    def is_for(self, hand) -> bool:
        """Whether this layout was made on ``hand`` (its identity; a path however it is spelt)."""
        return self.hand_identity == hand.identity

    @property
    def hash(self) -> str:
        """sha256 of the canonical JSON of hand identity + keypoints; identifies the layout in datasets
        (the same for a hand file however its path is spelt)."""
        return layout_hash(self.hand_identity, self.keypoint_records())

    def keypoint_records(self) -> list[dict]:
        """Keypoints as the JSON records of the file format (rounded as written)."""
        recs = []
        for i in range(self.num_keypoints):
            rec = {
                "id": int(self.kp_id[i]),
                "link": self.link_names[int(self.kp_link[i])],
                "pos": _round(self.kp_pos_link[i]),
                "normal": _round(self.kp_normal_link[i]),
                "area": float(np.format_float_scientific(self.kp_area[i], precision=6)),
                "region": int(self.kp_region[i]),
                "uv": _round(self.kp_uv[i]),
            }
            if self.kp_face[i] >= 0:
                rec["face"] = int(self.kp_face[i])
                rec["bary"] = [round(float(b), POS_DECIMALS) for b in self.kp_bary[i]]
            recs.append(rec)
        return recs

    def to_json(self) -> dict:
        kps = self.keypoint_records()
        return {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "name": self.name,
            "hand": self.hand,
            **({"hand_sha256": self.hand_sha256} if self.hand_sha256 else {}),
            "units": {"length": "m", "area": "m^2"},
            "min_spacing": self.min_spacing,
            "num_keypoints": len(kps),
            "regions": self.regions,
            "spec": self.spec,
            "keypoints": kps,
            "hash": layout_hash(self.hand_identity, kps),
        }

    def save(self, path: str | Path) -> Path:
        """Write the layout file (one keypoint per line, so diffs stay reviewable)."""
        path = Path(path)
        doc = self.to_json()
        kps = doc.pop("keypoints")
        head = json.dumps(doc, indent=1)
        lines = ",\n".join("  " + json.dumps(k, separators=(", ", ": ")) for k in kps)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(head[:-2] + ',\n "keypoints": [\n' + lines + "\n ]\n}\n")
        tmp.replace(path)  # atomic: readers never see a half-written file
        self.path = path
        return path

    def region_name(self, region_id: int) -> str:
        for r in self.regions:
            if r["id"] == region_id:
                return r.get("name", str(region_id))
        return str(region_id)


def _round(v) -> list[float]:
    return [round(float(x), POS_DECIMALS) for x in v]


def canonical_json(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True)


def layout_hash(hand: str, keypoints: list[dict]) -> str:
    """sha256 hex digest of the canonical JSON of ``{"hand": hand, "keypoints": keypoints}``."""
    return hashlib.sha256(canonical_json({"hand": hand, "keypoints": keypoints}).encode()).hexdigest()


def _json_close(a, b, atol: float, where: str) -> str | None:
    """None when two JSON-like values are equal up to ``atol`` on floats, else where they differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        if a.keys() != b.keys():
            return f"{where}: keys {sorted(a)} != {sorted(b)}"
        return next((d for k in a if (d := _json_close(a[k], b[k], atol, f"{where}.{k}"))), None)
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return f"{where}: length {len(a)} != {len(b)}"
        return next((d for i, (x, y) in enumerate(zip(a, b)) if (d := _json_close(x, y, atol, f"{where}[{i}]"))), None)
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool) and not isinstance(b, bool):
        return None if abs(a - b) <= atol else f"{where}: {a!r} != {b!r}"
    return None if a == b else f"{where}: {a!r} != {b!r}"


def reference_difference(layout: Layout, reference: Layout) -> str | None:
    """None when ``layout`` equals ``reference`` within :data:`REGEN_TOL`, else the first difference.

    Links, ids, regions and MANO faces must be equal; positions and uv within 1e-6 m, normals and
    barycentric coordinates within 1e-6, areas within a relative 1e-5; region and spec metadata
    (lengths in m, unit axes) within 1e-6.
    """
    tol = REGEN_TOL
    if layout.hand_identity != reference.hand_identity:
        return f"hand {layout.hand_identity!r} != {reference.hand_identity!r}"
    if layout.num_keypoints != reference.num_keypoints:
        return f"{layout.num_keypoints} keypoints != {reference.num_keypoints}"
    names = np.asarray(layout.link_names, dtype=object)[layout.kp_link]
    ref_names = np.asarray(reference.link_names, dtype=object)[reference.kp_link]
    for field_name, a, b in (("link", names, ref_names), ("id", layout.kp_id, reference.kp_id),
                             ("region", layout.kp_region, reference.kp_region), ("face", layout.kp_face, reference.kp_face)):
        bad = np.flatnonzero(a != b)
        if len(bad):
            return f"keypoints[{int(bad[0])}].{field_name}: {a[bad[0]]!r} != {b[bad[0]]!r}"
    for field_name, a, b, atol in (("pos", layout.kp_pos_link, reference.kp_pos_link, tol["length_m"]),
                                   ("uv", layout.kp_uv, reference.kp_uv, tol["length_m"]),
                                   ("normal", layout.kp_normal_link, reference.kp_normal_link, tol["unit"]),
                                   ("bary", layout.kp_bary, reference.kp_bary, tol["unit"])):
        err = np.abs(a - b).reshape(len(a), -1).max(axis=1)
        if err.max(initial=0.0) > atol:
            i = int(np.argmax(err))
            return f"keypoints[{i}].{field_name} differs by {err[i]:.3g} (> {atol:g})"
    rel = np.abs(layout.kp_area - reference.kp_area) / np.abs(reference.kp_area)
    if rel.max(initial=0.0) > tol["area_rel"]:
        i = int(np.argmax(rel))
        return f"keypoints[{i}].area differs by a relative {rel[i]:.3g} (> {tol['area_rel']:g})"
    meta = {"regions": layout.regions, "spec": layout.spec, "min_spacing": layout.min_spacing}
    ref_meta = {"regions": reference.regions, "spec": reference.spec, "min_spacing": reference.min_spacing}
    return _json_close(json.loads(json.dumps(meta)), json.loads(json.dumps(ref_meta)), tol["length_m"], "layout")


def adopt_reference(layout: Layout, reference: Layout | None) -> Layout:
    """``reference``'s stored values (and so its hash) when ``layout`` matches it, else ``layout``.

    This is how regeneration keeps a layout's identity on every machine: the stored file is the
    reference, and a regenerated layout within :data:`REGEN_TOL` of it *is* it.
    """
    if reference is None or reference_difference(layout, reference) is not None:
        return layout
    return replace(reference, name=layout.name, path=layout.path)


def list_layouts() -> list[str]:
    """Names of the layouts shipped in ``keypoint_layouts/``."""
    return sorted(p.stem for p in LAYOUT_DIR.glob("*.json"))


def resolve_layout_path(name_or_path: str | Path) -> Path:
    """A shipped layout name (``shadow_456``) or a path to a layout file."""
    p = Path(name_or_path)
    if p.suffix == ".json" and p.exists():
        return p
    shipped = LAYOUT_DIR / f"{name_or_path}.json"
    if shipped.exists():
        return shipped
    if p.suffix == ".json":
        raise FileNotFoundError(f"{p}: layout file not found")
    raise KeyError(f"unknown layout {str(name_or_path)!r}; shipped layouts: {', '.join(list_layouts())}")


def load_layout(name_or_path: str | Path, check_hash: bool = True) -> Layout:
    """Load a layout by shipped name or file path into arrays; raises ValueError naming the file/field."""
    path = resolve_layout_path(name_or_path)
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    layout = layout_from_json(doc, source=str(path))
    layout.path = path
    if check_hash and doc.get("hash") and doc["hash"] != layout.hash:
        raise ValueError(f"{path}: field 'hash' does not match the keypoints (file edited by hand? run validate)")
    return layout


def _finite_number(x) -> bool:
    """A JSON number that is finite (``true`` is no coordinate, though Python counts it an int)."""
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def layout_from_json(doc: dict, source: str = "<layout>") -> Layout:
    """Parse and schema-check a layout document (see module docstring)."""
    if not isinstance(doc, dict):
        raise ValueError(f"{source}: top level must be an object")
    if doc.get("format") != FORMAT_NAME:
        raise ValueError(f"{source}: field 'format' must be {FORMAT_NAME!r}, got {doc.get('format')!r}")
    if doc.get("version") != FORMAT_VERSION:
        raise ValueError(f"{source}: field 'version' {doc.get('version')!r} is not supported (reader knows {FORMAT_VERSION})")
    for key in ("name", "hand", "keypoints"):
        if key not in doc:
            raise ValueError(f"{source}: missing field {key!r}")
    units = doc.get("units", {"length": "m", "area": "m^2"})
    if units.get("length") != "m" or units.get("area") != "m^2":
        raise ValueError(f"{source}: field 'units' must be {{'length': 'm', 'area': 'm^2'}}, got {units}")
    kps = doc["keypoints"]
    if not isinstance(kps, list) or not kps:
        raise ValueError(f"{source}: field 'keypoints' must be a non-empty list")
    link_names: list[str] = []
    link_index: dict[str, int] = {}
    cols: dict[str, list] = {k: [] for k in ("link", "pos", "normal", "area", "region", "uv", "id", "face", "bary")}
    for i, kp in enumerate(kps):
        where = f"{source}: keypoints[{i}]"
        if not isinstance(kp, dict):
            raise ValueError(f"{where} must be an object")
        missing = [k for k in _KP_REQUIRED if k not in kp]
        if missing:
            raise ValueError(f"{where} misses field(s) {', '.join(missing)}")
        for key, n in (("pos", 3), ("normal", 3), ("uv", 2)):
            v = kp[key]
            if not (isinstance(v, list) and len(v) == n and all(_finite_number(x) for x in v)):
                raise ValueError(f"{where}.{key} must be a list of {n} finite numbers, got {v!r}")
        if not _finite_number(kp["area"]) or not kp["area"] > 0:
            raise ValueError(f"{where}.area must be a positive finite number (m^2), got {kp['area']!r}")
        for key in ("id", "region"):
            if not isinstance(kp[key], int) or isinstance(kp[key], bool):
                raise ValueError(f"{where}.{key} must be an integer, got {kp[key]!r}")
        if not isinstance(kp["link"], str):
            raise ValueError(f"{where}.link must be a string")
        if kp["link"] not in link_index:
            link_index[kp["link"]] = len(link_names)
            link_names.append(kp["link"])
        face = kp.get("face", -1)
        bary = kp.get("bary", [0.0, 0.0, 0.0])
        if "face" in kp and not (isinstance(bary, list) and len(bary) == 3 and abs(sum(bary) - 1.0) < 1e-5):
            raise ValueError(f"{where}.bary must be 3 barycentric coordinates summing to 1, got {bary!r}")
        cols["link"].append(link_index[kp["link"]])
        for key in ("pos", "normal", "area", "region", "uv", "id"):
            cols[key].append(kp[key])
        cols["face"].append(face)
        cols["bary"].append(bary)
    ids = np.asarray(cols["id"], dtype=np.int64)
    uniq, counts = np.unique(ids, return_counts=True)
    if np.any(counts > 1):
        raise ValueError(f"{source}: duplicate keypoint id(s) {uniq[counts > 1][:10].tolist()}")
    normals = np.asarray(cols["normal"], dtype=np.float64)
    bad = np.flatnonzero(np.abs(np.linalg.norm(normals, axis=1) - 1.0) > 1e-4)
    if len(bad):
        raise ValueError(f"{source}: keypoints[{int(bad[0])}].normal is not a unit vector")
    return Layout(
        name=str(doc["name"]),
        hand=str(doc["hand"]),
        link_names=link_names,
        kp_link=np.asarray(cols["link"], dtype=np.int64),
        kp_pos_link=np.asarray(cols["pos"], dtype=np.float64),
        kp_normal_link=normals,
        kp_area=np.asarray(cols["area"], dtype=np.float64),
        kp_region=np.asarray(cols["region"], dtype=np.int64),
        kp_uv=np.asarray(cols["uv"], dtype=np.float64),
        kp_id=ids,
        kp_face=np.asarray(cols["face"], dtype=np.int64),
        kp_bary=np.asarray(cols["bary"], dtype=np.float64),
        regions=list(doc.get("regions", [])),
        min_spacing=float(doc.get("min_spacing", 0.0)),
        spec=dict(doc.get("spec", {})),
        hand_sha256=str(doc["hand_sha256"]) if doc.get("hand_sha256") else None,
    )
