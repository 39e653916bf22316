"""The frame picture of ``inspect --png``: drawn from a real store, contact colours where contact is, readable axes."""

import numpy as np

from fbi_data.cli import main as cli_main
from fbi_data.episode_scene import load_episode_scene
from fbi_data.pictures.frame import FramePicture
from fbi_data.pictures.tactile_map import CONTACT_CMAP


def test_png_has_contact_colours_exactly_when_the_frame_touches(small_store, tmp_path, capsys):
    from PIL import Image

    from fbi_data.dataset import open_dataset

    ds = open_dataset(small_store)
    episode = max(range(ds.num_episodes), key=lambda e: int(ds.get("tactile", e).sum()))
    scene = load_episode_scene(ds, episode)
    touching = scene.arrays["tactile"].sum(1)
    frames = {"touch": int(np.argmax(touching))}
    if (touching == 0).any():
        frames["free"] = int(np.flatnonzero(touching == 0)[0])
    assert touching[frames["touch"]] > 0
    import matplotlib

    cmap = matplotlib.colormaps[CONTACT_CMAP]
    for kind, frame in frames.items():
        png = tmp_path / f"{kind}.png"
        assert cli_main(["inspect", str(small_store), "--episode", str(episode), "--frame", str(frame), "--png", str(png)]) == 0
        img = np.asarray(Image.open(png).convert("RGB"), dtype=float) / 255
        assert img.shape == (900, 1600, 3)
        tmap = img[80:820, 1000:1480]  # the tactile map, left of its colour bar
        ref = cmap(np.linspace(0, 1, 32))[:, :3]
        near = np.min(np.linalg.norm(tmap[:, :, None] - ref[None, None], axis=-1), axis=-1) < 0.08
        assert (near.sum() > 30) == (kind == "touch"), (kind, near.sum())
    assert "wrote" in capsys.readouterr().out


def test_tick_labels_do_not_overlap(small_store):
    picture = FramePicture(load_episode_scene(small_store, 1))
    try:
        fig = picture.draw(3)
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        checked = 0
        for ax in fig.axes:
            for labels in (ax.get_xticklabels(), ax.get_yticklabels()):
                boxes = [t.get_window_extent(renderer) for t in labels if t.get_visible() and t.get_text()]
                for i, a in enumerate(boxes):
                    for b in boxes[i + 1:]:
                        assert not a.overlaps(b), (ax.get_title(), a, b)
                checked += len(boxes)
        assert checked >= 16  # four scene panels with x and y ticks
    finally:
        picture.close()
