"""``inspect --video`` frames/s on a Shadow 456 episode, against the previous renderer, in the same run.

Store: ``examples/shadow_cube.h5`` replayed with the defaults (Shadow 456 keypoints, 1024 points, the
Kinect camera), or ``--store``. Episode 0 (100 frames). Measured, each ``--repeats`` times, interleaved:

* ours: ``render_video`` (``VideoFrame``: static parts drawn once, what moves drawn with numpy), the whole
  command's work: scene loading, drawing, H.264 encoding through imageio-ffmpeg, the atomic rename;
* peer: the previous renderer, ``FramePicture`` (matplotlib redraws the whole figure each frame, painter's
  algorithm over the hand's triangles) at dpi 80 (1280 x 720), into the same writer with the same settings.

Run: ``python benchmarks/video_render.py [--store S] [--repeats 2]``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def old_renderer(store: Path, episode: int, out: Path) -> int:
    import imageio.v2 as imageio

    from fbi_data.dataset import open_dataset
    from fbi_data.pictures.frame import FramePicture
    from fbi_data.viewer.scene import load_episode_scene

    ds = open_dataset(store)
    scene = load_episode_scene(ds, episode)
    picture = FramePicture(scene, dpi=80)
    try:
        with imageio.get_writer(out, fps=float(ds.attrs.get("control_hz") or 25.0), codec="libx264", quality=7,
                                macro_block_size=8) as writer:
            for t in range(scene.num_frames):
                picture.draw(t)
                writer.append_data(picture.rgb())
    finally:
        picture.close()
    return scene.num_frames


def ours(store: Path, episode: int, out: Path) -> int:
    from fbi_data.pictures.video import render_video

    return render_video(store, episode, out, progress=False, overwrite=True)[1]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--store", type=Path, help="a replay store (default: examples/shadow_cube.h5 replayed)")
    p.add_argument("--episode", type=int, default=0)
    p.add_argument("--repeats", type=int, default=2)
    args = p.parse_args()
    work = Path(tempfile.mkdtemp(prefix="video-bench-"))
    store = args.store
    if store is None:
        store = work / "cube.zarr"
        subprocess.run([sys.executable, "-m", "fbi_data.cli", "replay", "--traj", str(ROOT / "examples/shadow_cube.h5"),
                        "--out", str(store), "--quiet"], check=True)
    rows: dict[str, list[float]] = {"ours (VideoFrame)": [], "previous renderer (FramePicture)": []}
    frames = 0
    for _ in range(args.repeats):
        for name, fn in (("ours (VideoFrame)", ours), ("previous renderer (FramePicture)", old_renderer)):
            out = work / f"{'ours' if 'ours' in name else 'old'}.mp4"
            t0 = time.perf_counter()
            frames = fn(store, args.episode, out)
            rows[name].append(frames / (time.perf_counter() - t0))
    load = os.getloadavg()[0]
    print(f"\n{frames} frames at 1280 x 720, {os.cpu_count()} CPU cores, load average {load:.1f}")
    print("| renderer | frames/s (each run) | best | vs previous |\n| --- | --- | ---: | ---: |")
    base = max(rows["previous renderer (FramePicture)"])
    for name, fps in rows.items():
        print(f"| {name} | {', '.join(f'{f:.1f}' for f in fps)} | {max(fps):.1f} | {max(fps) / base:.1f}x |")


if __name__ == "__main__":
    main()
