"""``fbi-data inspect``: a text summary of a replay dataset (its pictures and videos: ``fbi_data.pictures``)."""

from __future__ import annotations

from pathlib import Path

from fbi_data.dataset import open_dataset
from fbi_data.dataset.format import DatasetError
from fbi_data.dataset.lock import writer_holding


def format_summary(path: str | Path) -> str:
    """Human-readable summary: completion, counts, arrays, contact statistics and provenance."""
    ds = open_dataset(path)
    s = ds.summary()
    a = ds.attrs
    problems = ds.cheap_problems()
    writer = writer_holding(path)
    if problems:
        status = f"DAMAGED ({problems[0]}; run fbi-data verify {path})"
    elif s["complete"]:
        status = "complete"
    elif writer:
        status = f"INCOMPLETE (being written now by {writer})"
    else:
        status = "INCOMPLETE (interrupted; finish it with fbi-data replay --resume)"
    lines = [
        f"{s['path']}: {s['format']} v{s['format_version']} (zarr format {s['zarr_format']}), {status}",
        f"  episodes: {s['episodes']}  frames: {s['frames']}  (length min {s['episode_length']['min']}, "
        f"mean {s['episode_length']['mean']:.1f}, max {s['episode_length']['max']})",
        f"  hand: {a.get('hand')}  layout: {a.get('layout_name')} ({str(a.get('layout_hash'))[:12]})  "
        f"sensor layout: {a.get('sensor_layout_name')}  control: {a.get('control_hz')} Hz",
        f"  source: {a.get('source_file')} (sha256 {str(a.get('source_sha256'))[:12]})",
        "  arrays:",
    ]
    for key, info in s["arrays"].items():
        lines.append(f"    {key:<18} {str(tuple(info['shape'])):<18} {info['dtype']}")
    if s["frames"] and {"tactile", "tactile_force"} <= set(ds.keys) and not problems:
        try:
            tact, force = ds.get("tactile"), ds.get("tactile_force")
        except Exception as exc:  # noqa: BLE001 - a damaged chunk raises whatever its codec raises
            raise DatasetError(f"{path}: data/tactile or data/tactile_force cannot be read ({type(exc).__name__}: "
                               f"{exc}); run fbi-data verify {path}") from None
        lines.append(
            f"  contact: {100 * tact.any(axis=1).mean():.1f} % of frames touch, "
            f"{tact.sum(axis=1).mean():.1f} keypoints in contact per frame on average, "
            f"max force {force.max():.2f} N"
        )
    return "\n".join(lines)
