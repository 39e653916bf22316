import json

import pytest

from fbi_data.layouts.validate import validate_file


def _write(tmp_path, doc, recompute_hash=True):
    from fbi_data.layouts.format import layout_from_json

    if recompute_hash:
        doc["hash"] = layout_from_json(doc).hash
    p = tmp_path / "l.json"
    p.write_text(json.dumps(doc))
    return p


@pytest.fixture
def doc(sensor_148):
    return json.loads(sensor_148.path.read_text())


def test_shipped_file_is_valid(sensor_148, shadow):
    layout, rep = validate_file(sensor_148.path, shadow)
    assert rep.ok and layout.num_keypoints == 148


def test_off_surface_keypoint_is_an_error(tmp_path, doc, shadow):
    doc["keypoints"][7]["pos"][1] -= 0.001  # 1 mm off the palm side
    _, rep = validate_file(_write(tmp_path, doc), shadow)
    assert any("id 7" in e and "off the link surface" in e for e in rep.errors)


def test_close_neighbours_are_an_error(tmp_path, doc, shadow):
    doc["min_spacing"] = 0.0065  # palm sensors are 6.0 mm apart
    _, rep = validate_file(_write(tmp_path, doc), shadow)
    assert any("from a neighbour" in e for e in rep.errors)


def test_unknown_link_and_region(tmp_path, doc, shadow):
    doc["keypoints"][0]["link"] = "robot0:nothing"
    doc["keypoints"][1]["region"] = 77
    _, rep = validate_file(_write(tmp_path, doc), shadow)
    assert any("'robot0:nothing'" in e for e in rep.errors)
    assert any("region id(s) [77]" in e for e in rep.errors)


def test_inward_normal_is_an_error(tmp_path, doc, shadow):
    doc["keypoints"][3]["normal"] = [-x for x in doc["keypoints"][3]["normal"]]
    _, rep = validate_file(_write(tmp_path, doc), shadow)
    assert any("id 3" in e and "into the surface" in e for e in rep.errors)


def test_duplicate_ids_and_stale_hash(tmp_path, doc, shadow):
    doc["keypoints"][2]["id"] = doc["keypoints"][1]["id"]
    _, rep = validate_file(_write(tmp_path, doc, recompute_hash=False), shadow)
    assert any("duplicate keypoint id" in e for e in rep.errors)
    doc = json.loads(json.dumps(doc))
    doc["keypoints"][2]["id"] = 9999
    _, rep = validate_file(_write(tmp_path, doc, recompute_hash=False), shadow)
    assert any("'hash'" in e for e in rep.errors)
