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
