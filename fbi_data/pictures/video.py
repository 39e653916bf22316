"""``fbi-data inspect --video``: an episode rendered frame by frame into an mp4 (imageio + its ffmpeg plugin).

Each frame shows the panels of the frame picture at 1280 x 720 (``fbi_data.pictures.video_frame``: the
static parts drawn once, what moves drawn with numpy); the file is written under a temporary name beside
the target and renamed when complete, so a killed render leaves no mp4 that looks whole.
"""

from __future__ import annotations

from pathlib import Path

from tqdm import tqdm

from fbi_data.pictures.video_frame import VideoFrame


def render_video(store: str | Path, episode: int, out: str | Path, fps: float | None = None,
                 progress: bool = True, overwrite: bool = False) -> tuple[Path, int]:
    """Write episode ``episode`` of ``store`` to the mp4 ``out`` at ``fps`` (default: the store's
    control rate); an existing file is refused unless ``overwrite``, and the file appears only once
    complete. Returns the path and the number of frames written."""
    import imageio.v2 as imageio

    from fbi_data.dataset import open_dataset
    from fbi_data.dataset.format import DatasetError
    from fbi_data.episode_scene import load_episode_scene
    from fbi_data.output import atomic_output, check_output_file

    ds = open_dataset(store)
    if not 0 <= episode < ds.num_episodes:
        raise DatasetError(f"{store}: episode {episode} out of range (0..{ds.num_episodes - 1})")
    out = Path(out)
    if out.suffix.lower() != ".mp4":
        raise ValueError(f"{out}: the video is written as mp4; give a path ending in .mp4")
    check_output_file(out, overwrite)
    scene = load_episode_scene(ds, episode)
    fps = float(fps or ds.attrs.get("control_hz") or 25.0)
    picture = VideoFrame(scene)
    with atomic_output(out, overwrite) as tmp, \
            imageio.get_writer(tmp, fps=fps, codec="libx264", quality=7, macro_block_size=8,
                               ffmpeg_params=["-preset", "veryfast"]) as writer:  # the encoder keeps up
        for t in tqdm(range(scene.num_frames), desc=f"video of episode {episode}", unit="frame",
                      disable=not progress):
            writer.append_data(picture.pixels(t))
    return out, scene.num_frames
