import json

import numpy as np
import pytest

from fbi_data.layouts.format import LAYOUT_DIR, layout_from_json, list_layouts, load_layout


def test_shipped_layouts_load_with_documented_arrays():
    names = list_layouts()
    assert {"shadow_456", "shadow_sensor_148", "allegro_558", "mano_468"} <= set(names)
    for name in names:
        L = load_layout(name)
        K = L.num_keypoints
        assert L.kp_link.shape == (K,) and L.kp_link.dtype == np.int64
        assert L.kp_pos_link.shape == (K, 3) and L.kp_normal_link.shape == (K, 3)
        assert L.kp_area.shape == (K,) and np.all(L.kp_area > 0)
        assert L.kp_region.shape == (K,) and L.kp_uv.shape == (K, 2)
        assert L.kp_link.max() < len(L.link_names)
        np.testing.assert_allclose(np.linalg.norm(L.kp_normal_link, axis=1), 1.0, atol=1e-5)
        assert len(L.hash) == 64 and L.hash == json.loads((LAYOUT_DIR / f"{name}.json").read_text())["hash"]


def test_save_load_roundtrip_keeps_hash(tmp_path, shadow_456):
    out = shadow_456.save(tmp_path / "copy.json")
    again = load_layout(out)
    assert again.hash == shadow_456.hash
    np.testing.assert_array_equal(again.kp_pos_link, shadow_456.kp_pos_link)


def test_hash_changes_when_a_keypoint_moves(shadow_456):
    doc = json.loads(shadow_456.path.read_text())
    doc["keypoints"][5]["pos"][0] += 1e-4
    moved = layout_from_json(doc)
    assert moved.hash != shadow_456.hash


def _doc(shadow_456):
    return json.loads(shadow_456.path.read_text())


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda d: d.update(version=99), "'version'"),
        (lambda d: d.update(format="nope"), "'format'"),
        (lambda d: d["keypoints"][3].pop("normal"), "keypoints[3] misses field(s) normal"),
        (lambda d: d["keypoints"][4].update(id=d["keypoints"][0]["id"]), "duplicate keypoint id"),
        (lambda d: d["keypoints"][2].update(area=-1.0), "keypoints[2].area"),
        (lambda d: d["keypoints"][2].update(pos=[0.0, 0.0]), "keypoints[2].pos"),
        (lambda d: d["keypoints"][2].update(normal=[0.0, 0.0, 2.0]), "not a unit vector"),
        (lambda d: d.update(units={"length": "mm", "area": "m^2"}), "'units'"),
    ],
)
def test_schema_errors_name_the_field(shadow_456, edit, message):
    doc = _doc(shadow_456)
    edit(doc)
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("(", r"\(").replace(")", r"\)")):
        layout_from_json(doc, source="x.json")


def test_hash_mismatch_is_reported(tmp_path, shadow_456):
    doc = _doc(shadow_456)
    doc["keypoints"][0]["pos"][2] += 1e-3
    p = tmp_path / "edited.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="'hash'"):
        load_layout(p)


def test_unknown_name_lists_shipped_layouts():
    with pytest.raises(KeyError, match="shadow_456"):
        load_layout("no_such_layout")
