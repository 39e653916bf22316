"""``inspect --video``: an mp4 with one frame per stored frame, frames that change, nothing partial left behind."""

import imageio.v2 as imageio
import numpy as np
import pytest

from fbi_data.cli import main as cli_main
from fbi_data.dataset import open_dataset
from fbi_data.pictures import video_frame
from fbi_data.pictures.video import render_video


def test_video_has_every_frame_and_they_change(small_store, tmp_path, capsys):
    out = tmp_path / "ep1.mp4"
    assert cli_main(["inspect", str(small_store), "--episode", "1", "--video", str(out)]) == 0
    captured = capsys.readouterr()
    assert "video of episode 1" in captured.err and "frames" in captured.out  # the progress bar, the result
    T = len(open_dataset(small_store).get("state", 1))
    with imageio.get_reader(out) as reader:
        frames = [np.asarray(f, dtype=int) for f in reader]
    assert len(frames) == T and frames[0].shape == (720, 1280, 3)
    assert np.abs(frames[0] - frames[-1]).sum(-1).astype(bool).sum() > 2000  # pixels changed over the episode
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ep1.mp4"]


def test_a_failed_render_leaves_no_video(small_store, tmp_path, monkeypatch):
    pixels = video_frame.VideoFrame.pixels

    def fail_at_third(self, t):
        if t == 3:
            raise RuntimeError("render stopped")
        return pixels(self, t)

    monkeypatch.setattr(video_frame.VideoFrame, "pixels", fail_at_third)
    with pytest.raises(RuntimeError):
        render_video(small_store, 0, tmp_path / "ep0.mp4", progress=False)
    assert list(tmp_path.iterdir()) == []


def test_video_frames_show_contact_where_it_is_and_text_readable_at_720p(small_store):
    import matplotlib

    from fbi_data.episode_scene import load_episode_scene
    from fbi_data.pictures.tactile_map import CONTACT_CMAP, OBJECT
    from fbi_data.pictures.video_frame import VideoFrame

    ds = open_dataset(small_store)
    episode = max(range(ds.num_episodes), key=lambda e: int(ds.get("tactile", e).sum()))
    scene = load_episode_scene(ds, episode)
    touching = scene.arrays["tactile"].sum(1)
    picture = VideoFrame(scene)
    ref = matplotlib.colormaps[CONTACT_CMAP](np.linspace(0, 1, 32))[:, :3]
    c0, r0, c1, r1 = picture._map_box

    def contact_pixels(t):
        img = picture.pixels(t)[r0:r1, c0:c1] / 255
        return int((np.min(np.linalg.norm(img[:, :, None] - ref[None, None], axis=-1), axis=-1) < 0.08).sum())

    touch = int(np.argmax(touching))
    assert contact_pixels(touch) > 30
    if (touching == 0).any():
        assert contact_pixels(int(np.flatnonzero(touching == 0)[0])) == 0
    img = picture.pixels(touch)
    assert img.shape == (720, 1280, 3)
    c0, r0, c1, r1 = picture.panels[0][1].box  # the top view of the scene: the object is drawn
    scene_px = img[r0:r1, c0:c1].astype(int)
    assert (np.abs(scene_px - np.round(255 * np.asarray(OBJECT))).sum(-1) < 120).sum() > 200
    title = (img[:40] < 100).all(-1)  # the dark ink of the title line
    rows = np.flatnonzero(title.any(1))
    assert rows.max() - rows.min() >= 14, "title text smaller than 14 px at 720p"
