"""``fbi-data inspect``: a text summary of a replay dataset (its pictures and videos: ``fbi_data.pictures``)."""

from __future__ import annotations

from pathlib import Path

from fbi_data.dataset import open_dataset


def format_summary(path: str | Path) -> str:
    """Human-readable summary: completion, counts, arrays, contact statistics and provenance."""
    ds = open_dataset(path)
    s = ds.summary()
    a = ds.attrs
    lines = [
        f"{s['path']}: {s['format']} v{s['format_version']} (zarr format {s['zarr_format']}), "
        + ("complete" if s["complete"] else "INCOMPLETE (interrupted; rerun with --resume)"),
        f"  episodes: {s['episodes']}  frames: {s['frames']}  (length min {s['episode_length']['min']}, "
        f"mean {s['episode_length']['mean']:.1f}, max {s['episode_length']['max']})",
        f"  hand: {a.get('hand')}  layout: {a.get('layout_name')} ({str(a.get('layout_hash'))[:12]})  "
        f"sensor layout: {a.get('sensor_layout_name')}  control: {a.get('control_hz')} Hz",
        f"  source: {a.get('source_file')} (sha256 {str(a.get('source_sha256'))[:12]})",
        "  arrays:",
    ]
    for key, info in s["arrays"].items():
        lines.append(f"    {key:<18} {str(tuple(info['shape'])):<18} {info['dtype']}")
    if s["frames"] and "tactile" in ds.keys:
        tact = ds.get("tactile")
        force = ds.get("tactile_force")
        lines.append(
            f"  contact: {100 * tact.any(axis=1).mean():.1f} % of frames touch, "
            f"{tact.sum(axis=1).mean():.1f} keypoints in contact per frame on average, "
            f"max force {force.max():.2f} N"
        )
    return "\n".join(lines)
