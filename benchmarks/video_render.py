"""``inspect --video`` frames/s on a Shadow 456 episode, against the previous renderer, in the same run.

Store: ``examples/shadow_cube.h5`` replayed with the defaults (Shadow 456 keypoints, 1024 points, the
Kinect camera), or ``--store``. Episode 0 (100 frames). Measured, each ``--repeats`` times, interleaved:

* ours: ``render_video`` (``VideoFrame``: static parts drawn once, what moves drawn with numpy), the whole
  command's work: scene loading, drawing, H.264 encoding through imageio-ffmpeg, the atomic rename;
* peer: the previous renderer, ``FramePicture`` (matplotlib redraws the whole figure each frame, painter's
  algorithm over the hand's triangles) at dpi 80 (1280 x 720), into the same writer with the same settings.

Reported per run: frames/s of wall time (what a user waits, on a shared machine), and frames per CPU
second of the drawing process and of the encoder (ffmpeg, a child process), which the machine's other
load does not change. Run: ``python benchmarks/video_render.py [--store S] [--repeats 2]``.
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
    from fbi_data.episode_scene import load_episode_scene
    from fbi_data.pictures.frame import FramePicture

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
    names = ("ours (VideoFrame)", "previous renderer (FramePicture)")
    rows: dict[str, list[tuple[float, float, float]]] = {name: [] for name in names}
    frames = 0
    for _ in range(args.repeats):
        for name, fn in zip(names, (ours, old_renderer)):
            out = work / f"{'ours' if 'ours' in name else 'old'}.mp4"
            t0, c0 = time.perf_counter(), os.times()
            frames = fn(store, args.episode, out)
            wall, c1 = time.perf_counter() - t0, os.times()
            # CPU seconds of this process (scene, drawing) and of its finished children (the ffmpeg encoder):
            # what the work costs on this CPU whatever else runs on the machine
            rows[name].append((frames / wall, frames / (c1.user + c1.system - c0.user - c0.system),
                               frames / max(c1.children_user + c1.children_system - c0.children_user
                                            - c0.children_system, 1e-9)))
    load = os.getloadavg()[0]
    print(f"\n{frames} frames at 1280 x 720, {os.cpu_count()} CPU cores, load average {load:.1f}")
    print("| renderer | frames/s wall (each run) | frames per CPU second: drawing process (each run) | "
          "frames per CPU second: encoder | wall vs previous (best) |\n| --- | --- | --- | --- | ---: |")
    base = max(r[0] for r in rows[names[1]])
    for name, runs in rows.items():
        cols = [", ".join(f"{r[i]:.1f}" for r in runs) for i in range(3)]
        print(f"| {name} | {cols[0]} | {cols[1]} | {cols[2]} | {max(r[0] for r in runs) / base:.1f}x |")


if __name__ == "__main__":
    main()
