"""``fbi-data inspect``: a text summary of a replay dataset and a picture of one frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fbi_data.dataset import open_dataset
from fbi_data.dataset.format import DatasetError
from fbi_data.dataset.lock import writer_holding
from fbi_data.output import atomic_output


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


def _flat_layout(layout) -> np.ndarray:
    """(K, 2) positions of the layout's keypoints on a flat map: the hand opened flat
    (all joints 0), keypoints projected on the plane of their two main directions."""
    from fbi_data.layouts.generate import hand_for
    from fbi_data.layouts.posing import keypoints_world, link_transforms

    hand = hand_for(layout.hand)
    kp, _ = keypoints_world(layout, link_transforms(hand, np.zeros(len(hand.joint_names))))
    centred = kp - kp.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    return centred @ vt[:2].T


def draw_frame(path: str | Path, episode: int, frame: int | None, png: str | Path,
               overwrite: bool = False) -> tuple[Path, int]:
    """Draw one frame: point cloud (by segment) with keypoints coloured by force, from two
    views, and the tactile readings on the flat layout map. Returns the PNG path (``.png`` added
    when ``png`` has no suffix) and frame. An existing file is refused unless ``overwrite``."""
    png = Path(png)
    if not png.suffix:
        png = png.with_name(png.name + ".png")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fbi_data.layouts.format import load_layout

    ds = open_dataset(path)
    if not 0 <= episode < ds.num_episodes:
        raise DatasetError(f"{path}: episode {episode} out of range (0..{ds.num_episodes - 1})")
    try:
        ep = ds.episode(episode)
    except Exception as exc:  # noqa: BLE001 - a damaged chunk raises whatever its codec raises
        raise DatasetError(f"{path}: episode {episode} cannot be read ({type(exc).__name__}: {exc}); "
                           f"run fbi-data verify {path}") from None
    T = len(ep["state"])
    if frame is None:
        frame = int(np.argmax(ep["tactile"].sum(axis=1)))
    if not 0 <= frame < T:
        raise DatasetError(f"{path}: frame {frame} out of range for episode {episode} (0..{T - 1})")
    pts, seg = ep["point_cloud"][frame], ep["point_segment"][frame]
    kp, force = ep["keypoints"][frame], ep["tactile_force"][frame]
    contact = ep["tactile"][frame].astype(bool)
    vmax = max(float(ep["tactile_force"].max()), 1e-3)

    fig = plt.figure(figsize=(17, 6))
    seg_colors = np.where(seg[:, None] == 0, [[0.95, 0.55, 0.15]], np.where(seg[:, None] > 0, [[0.55, 0.6, 0.7]], [[0.8, 0.8, 0.8]]))
    centre = kp.mean(axis=0)
    span = 0.6 * float(np.ptp(kp, axis=0).max() + 0.04)
    for i, (elev, azim, title) in enumerate([(60, -60, "scene (object orange, hand grey)"), (15, 30, "side view")]):
        ax = fig.add_axes([0.0 + 0.31 * i, 0.02, 0.34, 0.88], projection="3d")
        ax.scatter(*pts.T, s=2, c=seg_colors, alpha=0.5, depthshade=False)
        ax.scatter(*kp[~contact].T, s=3, c="0.2", alpha=0.25, depthshade=False)
        sc = ax.scatter(*kp[contact].T, s=18, c=force[contact], cmap="inferno_r", vmin=0, vmax=vmax, depthshade=False)
        ax.set_xlim(centre[0] - span, centre[0] + span)
        ax.set_ylim(centre[1] - span, centre[1] + span)
        ax.set_zlim(centre[2] - span, centre[2] + span)
        ax.view_init(elev=elev, azim=azim)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("x (m)", fontsize=8)
        ax.set_ylabel("y (m)", fontsize=8)
        ax.tick_params(labelsize=6)
    fig.colorbar(sc, cax=fig.add_axes([0.63, 0.2, 0.008, 0.55]), label="keypoint force (N)")
    ax = fig.add_axes([0.68, 0.06, 0.26, 0.8])
    try:
        layout = load_layout(ds.attrs["layout_name"])
        flat = _flat_layout(layout) if layout.hash == ds.attrs.get("layout_hash") else None
    except (FileNotFoundError, KeyError, ValueError):
        flat = None
    if flat is None:  # layout file not available here: fall back to a grid
        K = len(force)
        cols = int(np.ceil(np.sqrt(K)))
        flat = np.stack([np.arange(K) % cols, -(np.arange(K) // cols)], axis=1).astype(float)
    im = ax.scatter(flat[:, 0], flat[:, 1], c=force, s=22, cmap="inferno_r", vmin=0, vmax=vmax, edgecolors="0.6", linewidths=0.3)
    ax.set_aspect("equal")
    ax.set_axis_off()
    ax.set_title(f"tactile map: {int(contact.sum())} of {len(force)} keypoints in contact", fontsize=10)
    fig.colorbar(im, cax=fig.add_axes([0.955, 0.2, 0.008, 0.55]), label="force (N)")
    fig.suptitle(f"{Path(path).name}  episode {episode}  frame {frame}/{T - 1}", fontsize=11)
    with atomic_output(png, overwrite) as tmp:
        fig.savefig(tmp, dpi=100, format=png.suffix[1:])
    plt.close(fig)
    return png, frame
