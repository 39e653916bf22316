"""Validation of ``fbi-rl`` files: every problem found, each naming episode and field."""

from __future__ import annotations

import contextlib
import functools
from concurrent.futures import Executor
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from fbi_data.trajectory.format import (
    FORMAT_NAME,
    FORMAT_VERSION,
    MAX_EPISODE_FRAMES,
    OPTIONAL_FIELDS,
    PLAUSIBLE_BOUNDS,
    POSE_FIELDS,
    QUAT_NORM_TOL,
    REQUIRED_FIELDS,
)


@dataclass
class Problem:
    """One problem: ``episode`` is None for file-level problems."""

    kind: str
    field: str
    message: str
    episode: str | None = None

    def __str__(self) -> str:
        where = f"episode '{self.episode}', field '{self.field}'" if self.episode else f"field '{self.field}'"
        return f"{where}: {self.message} [{self.kind}]"


@dataclass
class ValidationReport:
    path: Path
    problems: list[Problem] = field(default_factory=list)
    summary: dict = field(default_factory=dict)
    episodes: dict[str, EpisodeInfo] = field(default_factory=dict)  # name -> what replay's plan needs of it

    @property
    def ok(self) -> bool:
        return not self.problems

    def add(self, kind: str, fld: str, message: str, episode: str | None = None) -> None:
        self.problems.append(Problem(kind, fld, message, episode))

    def format(self) -> str:
        if self.ok:
            s = self.summary
            lines = [
                f"{self.path}: valid {FORMAT_NAME} v{FORMAT_VERSION}",
                f"  hand: {s['hand']}  ({s['num_joints']} joints, control {s['control_hz']:g} Hz)",
                f"  episodes: {s['episodes']}  frames: {s['frames']}  (min {s['min_frames']}, max {s['max_frames']})",
                f"  objects: {', '.join(f'{k} x{v}' for k, v in s['objects'].items())}",
                f"  model_xml: {'yes' if s['model_xml'] else 'no'}",
                "  optional fields: "
                + (", ".join(f"{k} ({v}/{s['episodes']})" for k, v in s["optional_fields"].items()) or "none"),
            ]
            if s.get("success") is not None:
                lines.append(f"  success attribute: {s['success']}/{s['episodes']} episodes")
            return "\n".join(lines)
        head = f"{self.path}: {len(self.problems)} problem(s)"
        return "\n".join([head] + [f"  {self.path}: {p}" for p in self.problems])


def _attr(attrs, key):
    v = attrs[key]
    return v.decode() if isinstance(v, bytes) else v


def validate_file(path: str | Path, check_model: bool = True, pool: Executor | None = None) -> ValidationReport:
    """Check a trajectory file against the format, the hand model and the object registry; ``pool``: processes
    that check the episodes (:data:`EPISODES_PER_TASK` a task), the same report as without."""
    path = Path(path)
    report = ValidationReport(path)
    if not path.exists():
        report.add("missing-file", "-", "file not found")
        return report
    if path.is_dir():
        report.add("is-a-directory", "-", "is a directory, not an fbi-rl .h5 file")
        return report
    try:
        h5 = h5py.File(path, "r")
    except OSError as exc:  # h5py's text may span lines: keep it to one
        report.add("not-hdf5", "-", f"cannot open as HDF5: {' '.join(str(exc).split())[:200]}")
        return report
    with h5:
        _validate_open(h5, path, report, check_model, pool)
    return report


def _validate_open(h5: h5py.File, path: Path, report: ValidationReport, check_model: bool,
                   pool: Executor | None) -> None:
    from fbi_data.objects.registry import object_known

    a = h5.attrs
    for key in ("format", "format_version", "hand", "control_hz", "joint_names"):
        if key not in a:
            report.add("missing-attribute", key, "root attribute is missing")
    if "format" in a and str(_attr(a, "format")) != FORMAT_NAME:
        report.add("wrong-format", "format", f"is {_attr(a, 'format')!r}, expected {FORMAT_NAME!r}")
    if "format_version" in a and int(a["format_version"]) != FORMAT_VERSION:
        report.add("wrong-version", "format_version", f"is {int(a['format_version'])}, this toolkit reads {FORMAT_VERSION}")
    if "control_hz" in a and not (np.isfinite(float(a["control_hz"])) and float(a["control_hz"]) > 0):
        report.add("bad-value", "control_hz", f"must be a positive number, got {a['control_hz']}")
    joint_names = [n.decode() if isinstance(n, bytes) else str(n) for n in np.atleast_1d(a["joint_names"])] if "joint_names" in a else None
    if joint_names is not None and len(set(joint_names)) != len(joint_names):
        report.add("duplicate-joint", "joint_names", "joint names are not unique")

    hand_joints = None
    if "hand" in a and check_model:
        hand_joints = _hand_joints(str(_attr(a, "hand")), path, report)
    if joint_names is not None and hand_joints is not None:
        unknown = [n for n in joint_names if n not in hand_joints]
        if unknown:
            report.add(
                "unknown-joint",
                "joint_names",
                f"not joints of hand {_attr(a, 'hand')!r}: {', '.join(unknown[:8])}" + (" ..." if len(unknown) > 8 else ""),
            )
    model_nq, model_object = None, False
    if "model_xml" in a and check_model:
        from fbi_data.mjmodel.bodies import OBJECT_BODY, body_collision_geoms
        from fbi_data.mjmodel.files import compile_model_xml

        try:
            m = compile_model_xml(str(_attr(a, "model_xml")))
            model_nq = (m.nq, m.nv, m.nu)
        except ValueError as exc:
            report.add("bad-model", "model_xml", str(exc))
        else:
            try:  # a model that defines the object's geometry makes the episodes' object names labels
                model_object = body_collision_geoms(m, OBJECT_BODY) is not None
            except ValueError as exc:
                report.add("bad-model", "model_xml", f"body {OBJECT_BODY!r}: {exc}")

    if "data" not in h5 or not isinstance(h5["data"], h5py.Group):
        report.add("missing-group", "/data", "group of episodes is missing")
        return
    names = sorted(h5["data"].keys())
    if not names:
        report.add("no-episodes", "/data", "file holds no episodes")
    objects: dict[str, int] = {}
    optional_counts: dict[str, int] = {}
    frames = []
    successes = []
    J = len(joint_names) if joint_names is not None else None
    known = functools.cache(lambda obj: object_known(obj, base_dir=path.parent))
    for check in _check_all(h5, path, names, J, model_nq, pool):
        obj = check.info.object
        if obj is not None:
            objects[obj] = objects.get(obj, 0) + 1
            if not model_object and not known(obj):
                report.add("unknown-object", "object", f"{obj!r} is neither a registry object nor a mesh file", check.name)
        report.problems.extend(check.problems)
        for fld in check.optional:
            optional_counts[fld] = optional_counts.get(fld, 0) + 1
        if check.info.frames is not None:
            frames.append(check.info.frames)
        if check.success is not None:
            successes.append(check.success)
        report.episodes[check.name] = check.info
    report.summary = {
        "hand": str(_attr(a, "hand")) if "hand" in a else None,
        "num_joints": J,
        "control_hz": float(a["control_hz"]) if "control_hz" in a else float("nan"),
        "episodes": len(names),
        "frames": int(sum(frames)),
        "min_frames": int(min(frames)) if frames else 0,
        "max_frames": int(max(frames)) if frames else 0,
        "objects": objects,
        "model_xml": "model_xml" in a,
        "optional_fields": optional_counts,
        "success": int(sum(successes)) if successes else None,
    }


def _hand_joints(hand: str, path: Path, report: ValidationReport) -> set[str] | None:
    from fbi_data.hands import get_hand
    from fbi_data.hands.registry import MODEL_SUFFIXES

    candidate = hand
    if ("/" in hand or hand.endswith(MODEL_SUFFIXES)) and not Path(hand).is_absolute():  # beside the file
        candidate = str(path.parent / hand)
    try:
        return set(get_hand(candidate).joint_names)
    except (KeyError, FileNotFoundError, ValueError) as exc:
        report.add("unknown-hand", "hand", str(exc.args[0] if exc.args else exc))
        return None


@dataclass
class EpisodeInfo:
    """What replay's plan needs of a valid episode, read by the validation's own pass: ``object`` and
    ``object_scale`` (attributes), ``frames`` (the length of ``hand_qpos``) and whether it has ``goal_pose``."""

    object: str | None
    object_scale: float
    frames: int | None
    goal_pose: bool


@dataclass
class _EpisodeCheck:
    """One episode's problems (in the order a reader meets them) and counts, from :func:`check_episodes`;
    ``info.object`` is checked against the registry by the caller, once per name."""

    name: str
    problems: list[Problem]
    success: bool | None
    optional: list[str]
    info: EpisodeInfo


#: episodes a reader process checks per task (:func:`_check_all` with a pool)
EPISODES_PER_TASK = 16


def _check_all(h5: h5py.File, path: Path, names: list[str], J, model_dims, pool: Executor | None) -> list[_EpisodeCheck]:
    """Every episode's check, in ``names``' order: here, or split across ``pool`` (processes that open the
    file themselves: h5py holds the GIL, so threads would not overlap)."""
    if pool is None or len(names) <= EPISODES_PER_TASK:
        return [_check_episode(h5["data"], name, J, model_dims) for name in names]
    chunks = [names[i:i + EPISODES_PER_TASK] for i in range(0, len(names), EPISODES_PER_TASK)]
    futures = [pool.submit(check_episodes, str(path), chunk, J, model_dims) for chunk in chunks]
    return [check for f in futures for check in f.result()]


def check_episodes(path: str, names: list[str], J, model_dims) -> list[_EpisodeCheck]:
    """:func:`_check_episode` of each of ``names`` in the file at ``path`` (a reader process's task)."""
    with h5py.File(path, "r") as h5:
        return [_check_episode(h5["data"], name, J, model_dims) for name in names]


def _check_episode(data: h5py.Group, name: str, J, model_dims) -> _EpisodeCheck:
    report = ValidationReport(Path())  # collects this episode's problems
    g = data.get(name)
    if not isinstance(g, h5py.Group):
        report.add("not-a-group", "-", "entry under /data is not a group", name)
        return _EpisodeCheck(name, report.problems, None, [], EpisodeInfo(None, 1.0, None, False))
    # the group's members and attributes listed once: each h5py lookup costs about as much as a small read
    members = {}
    for key in set(g) & {*REQUIRED_FIELDS, *OPTIONAL_FIELDS, "qpos", "qvel", "ctrl"}:
        with contextlib.suppress(KeyError):  # a dangling link reads as missing, as ``key in g`` says
            members[key] = g[key]
    attrs = {key: g.attrs[key] for key in g.attrs}
    obj = None
    if "object" not in attrs:
        report.add("missing-attribute", "object", "episode attribute is missing", name)
    else:
        obj = str(_attr(attrs, "object"))
    scale = 1.0
    if "object_scale" in attrs:
        scale = float(attrs["object_scale"])
        if not (np.isfinite(scale) and scale > 0):
            report.add("bad-value", "object_scale", f"must be positive, got {scale}", name)
    T, optional = _check_fields(members, name, J, model_dims, report)
    return _EpisodeCheck(name, report.problems, bool(attrs["success"]) if "success" in attrs else None, optional,
                         EpisodeInfo(obj, scale, T, "goal_pose" in members))


def _check_fields(members: dict, name: str, J, model_dims, report: ValidationReport) -> tuple[int | None, list[str]]:
    """The episode's datasets checked (shapes, dtypes, finite, plausible, unit quaternions): its frame count
    and the optional fields it has."""
    T = None
    optional: list[str] = []
    for fld in REQUIRED_FIELDS:
        if fld not in members:
            report.add("missing-field", fld, "required dataset is missing", name)
    for fld in ("hand_qpos", "object_pose"):
        if fld in members:
            shape = getattr(members[fld], "shape", None)  # None: a group, reported below
            T = shape[0] if shape else None
            break
    if T == 0:
        report.add("empty-episode", "hand_qpos", "episode has zero frames", name)
    if T is not None and T > MAX_EPISODE_FRAMES:
        report.add("too-long", "hand_qpos", f"declares {T:,} frames, more than the {MAX_EPISODE_FRAMES:,} an episode "
                   "may have (split it into episodes)", name)
        return T, optional
    widths = {"J": J, "nq": model_dims[0] if model_dims else None, "nv": model_dims[1] if model_dims else None,
              "nu": model_dims[2] if model_dims else None}
    for fld, shape in {**REQUIRED_FIELDS, **OPTIONAL_FIELDS}.items():
        if fld not in members:
            continue
        if fld in OPTIONAL_FIELDS:
            optional.append(fld)
        ds = members[fld]
        if not isinstance(ds, h5py.Dataset):
            report.add("misshapen", fld, "is not a dataset", name)
            continue
        if not _shape_ok(ds.shape, shape, T, widths):
            report.add("misshapen", fld, f"shape {ds.shape}, expected {_shape_str(shape, T, widths)}", name)
            continue
        if ds.dtype.kind not in "fiub":
            report.add("bad-dtype", fld, f"dtype {ds.dtype} is not numeric", name)
            continue
        data = ds[()]
        if data.dtype.kind == "f" and not np.all(np.isfinite(data)):
            bad = np.argwhere(~np.isfinite(np.atleast_1d(data)))
            report.add("non-finite", fld, f"{len(bad)} NaN/inf value(s), first at index {tuple(bad[0])}", name)
            continue
        if _implausible(data, fld, name, report):
            continue
        if fld in POSE_FIELDS:
            q = np.atleast_2d(data)[:, 3:7]
            err = np.abs(np.linalg.norm(q, axis=1) - 1.0)
            if np.any(err > QUAT_NORM_TOL):
                i = int(np.argmax(err))
                report.add(
                    "quaternion-norm",
                    fld,
                    f"{int(np.sum(err > QUAT_NORM_TOL))} quaternion(s) off unit norm by > {QUAT_NORM_TOL}, "
                    f"worst |q| = {np.linalg.norm(q[i]):.4f} at frame {i}",
                    name,
                )
    for fld in ("qpos", "qvel", "ctrl"):
        if fld in members and model_dims is None:
            report.add("state-without-model", fld, "full MuJoCo state needs the root attribute 'model_xml'", name)
    return T, optional


def _implausible(data: np.ndarray, fld: str, episode: str, report: ValidationReport) -> bool:
    """Reports (and says whether) ``fld`` holds values beyond :data:`PLAUSIBLE_BOUNDS`."""
    if fld not in PLAUSIBLE_BOUNDS:
        return False
    cols, bound, unit = PLAUSIBLE_BOUNDS[fld]
    values = np.abs(np.atleast_2d(data)[:, cols].astype(np.float64))
    beyond = values > bound
    if not beyond.any():
        return False
    frame, col = np.argwhere(beyond)[0]
    report.add("implausible", fld, f"{int(beyond.sum())} value(s) beyond +-{bound:g} {unit}, first "
               f"{float(np.atleast_2d(data)[frame, cols][col]):.6g} at frame {frame}, column {col}", episode)
    return True


def _dim_ok(actual: int, want, T, widths) -> bool:
    if isinstance(want, int):
        return actual == want
    if want == "T":
        return T is None or actual == T
    w = widths.get(want)
    return w is None or actual == w


def _shape_ok(shape, want, T, widths) -> bool:
    if want and want[0] == "T?":  # (7,) or (T, 7)
        return shape == (want[1],) or (len(shape) == 2 and _dim_ok(shape[0], "T", T, widths) and shape[1] == want[1])
    return len(shape) == len(want) and all(_dim_ok(a, w, T, widths) for a, w in zip(shape, want))


def _shape_str(want, T, widths) -> str:
    if want and want[0] == "T?":
        return f"({want[1]},) or ({T}, {want[1]})"
    dims = [str(T) if w == "T" else str(widths.get(w) or w) if isinstance(w, str) else str(w) for w in want]
    return "(" + ", ".join(dims) + ("," if len(dims) == 1 else "") + ")"
