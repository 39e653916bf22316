"""The store viewer: driven through its Python API, on a store being written and a Zarr-3 store, and in a real
browser (mark ``browser``): the page draws the scene and moving the frame slider changes the picture."""

import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from fbi_data.dataset import DatasetWriter, open_dataset
from fbi_data.pictures.tactile_map import NO_CONTACT
from fbi_data.viewer.app import StoreViewer
from fbi_data.viewer.panels import CURSOR, link_groups


@pytest.fixture
def viewer(small_store, free_port):
    v = StoreViewer(small_store, port=free_port())
    yield v
    v.stop()


def test_frames_episodes_and_layers(viewer):
    view = viewer.open_view(viewer.server)
    assert view.episode == 0 and view.frame == 0 and view.g_frame.max == view.data.scene.num_frames - 1
    view.set_frame(7)
    assert view.frame == 7 and view.g_frame.value == 7 and "frame 7** /" in view.g_info.content
    name, hand = next(iter(view._meshes.items()))
    link = list(view.data.scene.link_meshes).index(name)
    assert np.allclose(hand.position, view.data.scene.link_world[7, link, :3, 3])
    assert not any("forearm" in n for n in view._meshes)  # left out, as in the pictures
    view.step(1)
    assert view.frame == 8
    view.step(-100)  # clamped to the episode
    assert view.frame == 0
    view.g_layers["hand mesh"].value = False
    view.set_frame(8)
    assert not hand.visible and view._meshes["__object__"].visible
    view.set_episode(1)
    assert view.episode == 1 and view.frame == 0 and view.g_episode.value.startswith("1:")
    view.g_play.value = True  # play advances the frames on its own
    deadline = time.time() + 20
    while view.frame < 3 and time.time() < deadline:
        time.sleep(0.05)
    view.g_play.value = False
    assert view.frame >= 3


def _touching_view(viewer):
    """A view of the episode with the most contact."""
    view = viewer.open_view(viewer.server)
    view.set_episode(max(range(viewer.ds.num_episodes), key=lambda e: int(viewer.ds.get("tactile", e).sum())))
    return view


def test_contact_keypoints_stand_out_and_the_object_is_translucent(viewer):
    view = _touching_view(viewer)
    a = view.data.scene.arrays
    t = int(np.argmax(a["tactile"].sum(1)))
    view.set_frame(t)
    contact = a["tactile"][t].astype(bool)
    assert len(view.h_contact.points) == contact.sum() > 0 and len(view.h_other.points) == (~contact).sum()
    assert view.h_contact.point_size >= 3 * view.h_other.point_size
    grey = np.round(255 * np.asarray(NO_CONTACT))
    assert np.all(np.abs(view.h_contact.colors.astype(int) - grey).sum(1) > 60)  # none of them grey
    assert view._meshes["__object__"].opacity < 0.6


def test_panels_follow_the_frame(viewer):
    view = _touching_view(viewer)
    d = view.data
    a = d.scene.arrays
    touching = np.flatnonzero(a["tactile"].any(1))
    assert len(touching), "the small store touches"
    view.set_frame(0)
    series0, map0 = view.g_series.image.copy(), view.g_map.image.copy()
    view.set_frame(int(touching[-1]))
    cursor = np.all(np.abs(view.g_series.image.astype(int) - np.round(255 * np.asarray(CURSOR))) < 30, axis=-1)
    cursor0 = np.all(np.abs(series0.astype(int) - np.round(255 * np.asarray(CURSOR))) < 30, axis=-1)
    assert cursor.any(0).sum() >= 1 and np.flatnonzero(cursor.any(0)).mean() > np.flatnonzero(cursor0.any(0)).mean()
    assert np.abs(view.g_map.image.astype(int) - map0).sum(-1).astype(bool).sum() > 20  # contact discs coloured
    assert view.g_camera.image.shape[0] > 100 and (view.g_camera.image > 40).any(-1).sum() > 500  # the cloud is seen
    names = [n for n, _ in link_groups(d.scene)]
    assert len(names) > 10 and "palm" in " ".join(names)  # per link, from the store's layout


def test_a_users_hand_and_a_store_whose_layout_is_elsewhere(user_hand_file, tmp_path, free_port):
    from fbi_data.cli import main as cli_main
    from fbi_data.pictures.video_frame import VideoFrame

    traj, layout, store = tmp_path / "rl.h5", tmp_path / "my_layout.json", tmp_path / "data.zarr"
    assert cli_main(["rollout", "--hand", str(user_hand_file), "--object", "cube", "--episodes", "1", "--steps", "12",
                     "--out", str(traj), "--quiet"]) == 0
    assert cli_main(["layout", "auto", "--hand", str(user_hand_file), "--pitch", "0.006", "--out", str(layout)]) == 0
    assert cli_main(["replay", "--traj", str(traj), "--layout", str(layout), "--out", str(store), "--camera",
                     '{"width": 160, "height": 144, "fx": 126.0, "fy": 126.0, "cx": 80.0, "cy": 72.0}',
                     "--points", "256", "--quiet"]) == 0
    v = StoreViewer(store, port=free_port())
    try:
        view = v.open_view(v.server)
        view.set_frame(view.data.scene.num_frames - 1)
        groups = dict(link_groups(view.data.scene))
        assert {"index_distal", "thumb_distal"} <= set(groups)  # per link of the user's hand, from the store
        assert sum(len(i) for i in groups.values()) == view.data.scene.arrays["tactile"].shape[1]
        assert view.g_series.image.shape[0] > 100 and view.g_map.image.shape[0] > 100
        assert VideoFrame(view.data.scene).pixels(3).shape == (720, 1280, 3)
    finally:
        v.stop()


def test_a_store_being_written_shows_its_committed_episodes(small_store, tmp_path, free_port):
    store = tmp_path / "writing.zarr"
    shutil.copytree(small_store, store)
    ds = open_dataset(store)
    writer = DatasetWriter(store, {k: v for k, v in ds.attrs.items()}, resume=True)  # complete -> false
    v = StoreViewer(store, port=free_port())
    try:
        view = v.open_view(v.server)
        assert v.ds.num_episodes == 2 and "being written" in view.g_title.content
        writer.write_episode("extra", ds.episode(0))
        assert v.ds.num_episodes == 2 and v.reload() == 3 and len(view.g_episode.options) == 3
        view.set_episode(2)
        assert view.data.scene.name == "extra"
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
        view = v.open_view(v.server)
        assert v.ds.zarr_format == 3 and view.data.scene.episode == 1 and view.data.scene.link_world is not None
    finally:
        v.stop()


def _changed_pixels(a: Path, b: Path) -> int:
    from PIL import Image

    x = np.asarray(Image.open(a).convert("RGB"), dtype=int)
    y = np.asarray(Image.open(b).convert("RGB"), dtype=int)
    return int((np.abs(x - y).sum(-1) > 60).sum())


def _open(page, viewer):
    """Load the viewer in ``page`` (1400 x 850) and return the page's own view."""
    known = set(viewer.views)
    page.set_viewport_size({"width": 1400, "height": 850})
    page.goto(f"http://127.0.0.1:{viewer.port}")
    page.get_by_role("button", name="reload store").wait_for()
    deadline = time.time() + 60
    while not set(viewer.views) - known and time.time() < deadline:
        time.sleep(0.1)
    page.wait_for_timeout(2000)
    notice = page.locator(".mantine-Notification-closeButton")  # "software WebGL rendering detected"
    if notice.count():
        notice.first.click()
    return viewer.views[next(iter(set(viewer.views) - known))]


def _shows_frame(page, t: int) -> None:
    """Wait until the page's text says frame ``t``."""
    page.wait_for_function(f"/frame {t} \\/ \\d+:/.test(document.body.textContent)", polling=50)


def _wait(condition, seconds: float = 60) -> bool:
    deadline = time.time() + seconds
    while not condition() and time.time() < deadline:
        time.sleep(0.05)
    return condition()


@pytest.mark.browser
def test_browser_draws_scene_and_panels_and_keys_step_frames_not_the_camera(viewer, chromium_page, artifacts):
    from PIL import Image

    page = chromium_page
    shots = [artifacts / "viewer_first_frame.png", artifacts / "viewer_last_frame.png"]
    view = _open(page, viewer)
    last = view.data.scene.num_frames - 1
    page.wait_for_timeout(3000)  # software WebGL on a busy 2-core machine draws slowly
    page.screenshot(path=str(shots[0]))
    camera = view.target.camera
    before = (np.array(camera.position), np.array(camera.wxyz))
    slider = page.get_by_role("slider").first
    assert slider.get_attribute("aria-valuemax") == str(last)
    slider.focus()
    slider.press("ArrowRight")  # on the slider: the slider steps
    assert _wait(lambda: view.frame == 1)
    _shows_frame(page, 1)
    page.evaluate("document.activeElement.blur()")
    page.keyboard.press("ArrowRight")  # anywhere else on the page: the frame-step button
    assert _wait(lambda: view.frame == 2)
    page.keyboard.press("ArrowLeft")
    assert _wait(lambda: view.frame == 1)
    _shows_frame(page, 1)
    slider.focus()
    slider.press("End")  # the keyboard moves the slider as a user's drag does
    assert _wait(lambda: view.frame == last)
    _shows_frame(page, last)
    page.wait_for_timeout(4000)
    page.screenshot(path=str(shots[1]))
    assert np.allclose(camera.position, before[0]) and np.allclose(camera.wxyz, before[1]), "a key moved the camera"

    # the time-series panel is drawn, its cursor at the last frame (right of the plot)
    sizes = page.evaluate("[...document.images].map((i) => [i.naturalWidth, i.naturalHeight])")
    series = sizes.index(list(view.data.series.background.shape[1::-1]))
    panel = artifacts / "viewer_time_series.png"
    page.locator("img").nth(series).screenshot(path=str(panel))
    img = np.asarray(Image.open(panel).convert("RGB"), dtype=int)
    assert img.shape[1] > 200 and (np.abs(img - 255).sum(-1) > 60).mean() > 0.05, "the time series is not drawn"
    red = (img[..., 0] > 150) & (img[..., 1] < 90) & (img[..., 2] < 90)
    assert red.sum() > 50 and np.flatnonzero(red.any(0)).mean() > 0.6 * img.shape[1], "no cursor at the last frame"

    print(f"viewer screenshots: {shots[0]} {shots[1]} {panel}")
    scene = np.asarray(Image.open(shots[0]).convert("RGB"), dtype=int)[:, 340:1000]  # between the panels
    orange = (scene[..., 0] > 180) & (scene[..., 1] > 90) & (scene[..., 1] < 190) & (scene[..., 2] < 110)
    assert orange.sum() > 300, "the object (orange) is not drawn"
    assert (np.abs(scene - 255).sum(-1) > 60).sum() > 5000, "the scene is not drawn"
    changed = _changed_pixels(*shots)
    print(f"pixels changed between the first and last frame: {changed}")
    assert changed > 1000, "the picture did not change with the frame"


@pytest.mark.browser
def test_each_browser_tab_has_its_own_frame(viewer, chromium_page):
    first = _open(chromium_page, viewer)
    other_page = chromium_page.context.browser.new_page()  # a second tab: its own browsing context
    other_page.set_default_timeout(120_000)
    second = _open(other_page, viewer)
    assert first is not second and len(viewer.views) == 2
    last = first.data.scene.num_frames - 1
    slider = chromium_page.get_by_role("slider").first
    slider.focus()
    slider.press("End")
    assert _wait(lambda: first.frame == last)
    _shows_frame(chromium_page, last)
    other_page.wait_for_timeout(1000)
    assert second.frame == 0
    _shows_frame(other_page, 0)  # the second tab still shows its own frame
    other_page.get_by_role("slider").first.focus()
    other_page.get_by_role("slider").first.press("ArrowRight")
    assert _wait(lambda: second.frame == 1) and first.frame == last
