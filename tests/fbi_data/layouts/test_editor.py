"""The layout editor: edits through its Python callbacks, and a real browser session (mark ``browser``)."""

import json
import shutil
import time
from types import SimpleNamespace

import numpy as np
import pytest

from fbi_data.layouts.editor import LayoutEditor
from fbi_data.layouts.format import load_layout
from fbi_data.layouts.posing import keypoints_world


@pytest.fixture
def editor(tmp_path, sensor_148, shadow, free_port):
    path = tmp_path / "edit.json"
    shutil.copy(sensor_148.path, path)
    ed = LayoutEditor(load_layout(path), port=free_port(), hand=shadow)
    yield ed
    ed.stop()


def test_grid_edit_and_save(editor):
    editor.g_region.value = "ff_distal"
    editor._on_region()
    editor.g_rows.value = 2
    editor._on_grid()
    assert editor.layout.num_keypoints == 148 - 4
    editor.save()
    saved = load_layout(editor.save_path)
    assert saved.num_keypoints == 144 and saved.hash == editor.layout.hash
    assert next(g for g in saved.spec["grids"] if g["region"] == "ff_distal")["rows"] == 2


def test_a_page_of_another_site_cannot_reach_save(editor, handshake):
    from fbi_data.page_server import REFUSED

    assert handshake(editor.port, "http://evil.example.com") == (0, REFUSED)  # closed before any message
    assert handshake(editor.port, f"http://127.0.0.1:{editor.port}")[0] > 0


def test_click_adds_and_removes_points(editor):
    editor.g_region.value = "palm"
    editor._on_region()
    palm = editor.spec.region("palm")
    kp, nrm = keypoints_world(editor.layout, editor.T)
    k = int(np.flatnonzero(editor.layout.kp_region == palm.id)[0])
    # a ray from outside the palm, aimed between keypoint k and its neighbour: add a point there
    mid = 0.5 * (kp[k] + kp[k + 1])
    editor.g_mode.value = "add point"
    editor._on_click(SimpleNamespace(ray_origin=mid + 0.1 * nrm[k], ray_direction=-nrm[k]))
    assert editor.layout.num_keypoints == 149 and editor.spec.grid("palm").add_uv
    assert editor.valid
    editor.g_mode.value = "remove point"
    editor._on_click(SimpleNamespace(ray_origin=kp[k] + 0.1 * nrm[k], ray_direction=-nrm[k]))
    assert editor.layout.num_keypoints == 148 and editor.spec.grid("palm").remove == [[0, 0]]
    # select mode: clicking a fingertip keypoint selects that link's region
    editor.g_mode.value = "select link"
    tip = int(np.flatnonzero(editor.layout.kp_region == editor.spec.region("mf_distal").id)[2])
    kp, nrm = keypoints_world(editor.layout, editor.T)
    # start just above the keypoint: in the curled pose a neighbouring finger lies farther out along its normal
    editor._on_click(SimpleNamespace(ray_origin=kp[tip] + 0.004 * nrm[tip], ray_direction=-nrm[tip]))
    assert editor.g_region.value == "mf_distal" and "robot0:mfdistal" in editor.status


def test_bad_grid_is_refused_with_a_message(editor):
    editor.g_region.value = "ff_distal"
    editor._on_region()
    editor.g_mu.value = 9.0  # 9 mm margins on a 15.6 mm wide region
    editor._on_grid()
    assert "not applied" in editor.status and editor.layout.num_keypoints == 148


@pytest.mark.browser
def test_browser_edit_saves_file(editor, chromium_page, artifacts):
    page = chromium_page
    before = json.loads(editor.save_path.read_text())
    shot = artifacts / "layout_editor.png"
    page.goto(f"http://127.0.0.1:{editor.port}")
    page.get_by_role("button", name="Save").wait_for(timeout=90000)
    rows = page.get_by_label("rows")
    rows.fill("5")
    rows.press("Enter", no_wait_after=True)
    deadline = time.time() + 90  # software WebGL on a busy 2-core machine is slow
    while editor.spec.grid("palm").rows != 5 and time.time() < deadline:
        time.sleep(0.1)
    assert editor.spec.grid("palm").rows == 5
    # a real mouse click at the button (locator.click waits for a still page, which the
    # software renderer makes slow)
    box = page.get_by_role("button", name="Save").bounding_box()
    page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    deadline = time.time() + 90
    while json.loads(editor.save_path.read_text())["hash"] == before["hash"] and time.time() < deadline:
        time.sleep(0.1)
    page.wait_for_timeout(1500)  # let the software renderer draw the new points
    page.screenshot(path=str(shot))
    print(f"editor screenshot: {shot}")
    after = load_layout(editor.save_path)
    assert after.num_keypoints == 148 - 54 + 30  # palm 9x6 -> 5x6
    assert next(g for g in after.spec["grids"] if g["region"] == "palm")["rows"] == 5
    assert shot.stat().st_size > 10_000


@pytest.mark.parametrize("name, region", [("allegro_558", "ff_distal"), ("mano_468", "index3")])
def test_editor_works_for_other_hands(tmp_path, name, region, free_port):
    src = load_layout(name)
    path = tmp_path / f"{name}.json"
    shutil.copy(src.path, path)
    ed = LayoutEditor(load_layout(path), port=free_port())
    try:
        assert ed.valid and ed.layout.hash == src.hash
        ed.g_curl.value = 0.6
        ed._on_curl()
        ed.g_region.value = region
        ed._on_region()
        ed.g_cols.value = 2
        ed._on_grid()
        assert ed.layout.num_keypoints == src.num_keypoints - 4 and ed.valid
        ed.save()
        assert load_layout(path).num_keypoints == src.num_keypoints - 4
    finally:
        ed.stop()
