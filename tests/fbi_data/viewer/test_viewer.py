"""The store viewer: driven through its Python API, on a store being written and a Zarr-3 store, and in a real
browser (mark ``browser``): the page draws the scene and moving the frame slider changes the picture."""

import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from fbi_data.dataset import DatasetWriter, open_dataset
from fbi_data.viewer.app import StoreViewer


@pytest.fixture
def viewer(small_store, free_port):
    v = StoreViewer(small_store, port=free_port())
    yield v
    v.stop()


def test_frames_episodes_and_layers(viewer):
    assert viewer.scene.episode == 0 and viewer.frame == 0 and viewer.g_frame.max == viewer.scene.num_frames - 1
    viewer.set_frame(7)
    assert viewer.frame == 7 and viewer.g_frame.value == 7 and "frame 7 /" in viewer.g_info.content
    hand = next(iter(viewer._mesh_handles.values()))
    assert np.allclose(hand.position, viewer.scene.link_world[7, 0, :3, 3])
    viewer.g_layers["hand mesh"].value = False
    viewer.set_frame(8)
    assert not hand.visible and viewer._mesh_handles["__object__"].visible
    viewer.set_episode(1)
    assert viewer.scene.episode == 1 and viewer.frame == 0 and viewer.g_episode.value.startswith("1:")
    viewer.g_play.value = True  # play advances the frames on its own
    deadline = time.time() + 20
    while viewer.frame < 3 and time.time() < deadline:
        time.sleep(0.05)
    viewer.g_play.value = False
    assert viewer.frame >= 3


def test_a_store_being_written_shows_its_committed_episodes(small_store, tmp_path, free_port):
    store = tmp_path / "writing.zarr"
    shutil.copytree(small_store, store)
    ds = open_dataset(store)
    writer = DatasetWriter(store, {k: v for k, v in ds.attrs.items()}, resume=True)  # complete -> false
    v = StoreViewer(store, port=free_port())
    try:
        assert v.ds.num_episodes == 2 and "being written" in v.g_title.content
        writer.write_episode("extra", ds.episode(0))
        assert v.ds.num_episodes == 2 and v.reload() == 3 and len(v.g_episode.options) == 3
        v.set_episode(2)
        assert v.scene.name == "extra"
    finally:
        v.stop()
        writer.close()
    assert not open_dataset(store).complete  # the viewer wrote nothing


def test_a_zarr_format_3_store_opens(small_store, tmp_path, free_port):
    src = open_dataset(small_store)
    store = tmp_path / "v3.zarr"
    with DatasetWriter(store, src.attrs, zarr_format=3) as w:
        for i, name in enumerate(src.episode_names):
            w.write_episode(name, src.episode(i))
    v = StoreViewer(store, episode=1, port=free_port())
    try:
        assert v.ds.zarr_format == 3 and v.scene.episode == 1 and v.scene.link_world is not None
    finally:
        v.stop()


def _changed_pixels(a: Path, b: Path) -> int:
    from PIL import Image

    x = np.asarray(Image.open(a).convert("RGB"), dtype=int)
    y = np.asarray(Image.open(b).convert("RGB"), dtype=int)
    return int((np.abs(x - y).sum(-1) > 60).sum())


@pytest.mark.browser
def test_browser_draws_the_scene_and_the_slider_moves_it(viewer, chromium_page, artifacts):
    from PIL import Image

    page = chromium_page
    shots = [artifacts / "viewer_first_frame.png", artifacts / "viewer_last_frame.png"]
    last = viewer.scene.num_frames - 1
    page.goto(f"http://127.0.0.1:{viewer.port}")
    page.get_by_role("button", name="reload store").wait_for()
    page.wait_for_timeout(2000)
    notice = page.locator(".mantine-Notification-closeButton")  # "software WebGL rendering detected"
    if notice.count():
        notice.first.click()
    page.wait_for_timeout(3000)  # software WebGL on a busy 2-core machine draws slowly
    page.screenshot(path=str(shots[0]))
    slider = page.get_by_role("slider")
    assert slider.get_attribute("aria-valuemax") == str(last)
    slider.focus()
    slider.press("End")  # the keyboard moves the slider as a user's drag does
    deadline = time.time() + 60
    while viewer.frame != last and time.time() < deadline:
        time.sleep(0.1)
    assert viewer.frame == last
    page.wait_for_timeout(4000)
    page.screenshot(path=str(shots[1]))
    print(f"viewer screenshots: {shots[0]} {shots[1]}")
    scene = np.asarray(Image.open(shots[0]).convert("RGB"), dtype=int)[:, :700]  # left of the GUI panel
    orange = (scene[..., 0] > 180) & (scene[..., 1] > 90) & (scene[..., 1] < 190) & (scene[..., 2] < 110)
    assert orange.sum() > 500, "the object (orange) is not drawn"
    assert (np.abs(scene - 255).sum(-1) > 60).sum() > 5000, "the scene is not drawn"
    changed = _changed_pixels(*shots)
    print(f"pixels changed between the first and last frame: {changed}")
    assert changed > 1000, "the picture did not change with the frame"
