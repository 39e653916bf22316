import json

import numpy as np
from PIL import Image

from fbi_data.cli import main
from fbi_data.layouts.format import SPEC_DIR, load_layout


def test_list_and_show(capsys):
    assert main(["layout", "list"]) == 0
    out = capsys.readouterr().out
    assert "shadow_456" in out and "456" in out and "mano_468" in out
    assert main(["layout", "show", "shadow_456"]) == 0
    out = capsys.readouterr().out
    assert "robot0:ffdistal" in out and "per region" in out and "nearest-neighbour spacing" in out


def test_validate_exit_codes(tmp_path, capsys, sensor_148):
    assert main(["layout", "validate", str(sensor_148.path)]) == 0
    assert "ok, 148 keypoints" in capsys.readouterr().out
    doc = json.loads(sensor_148.path.read_text())
    doc["keypoints"][0]["pos"][1] -= 0.002
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    assert main(["layout", "validate", str(bad)]) == 1
    err = capsys.readouterr().err
    assert "INVALID" in err and "off the link surface" in err and "Traceback" not in err
    assert main(["layout", "validate", str(tmp_path / "missing.json")]) == 1


def test_unknown_layout_is_one_line(capsys):
    assert main(["layout", "show", "nope"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown layout 'nope'" in err[0]


def test_generate_to_file(tmp_path, capsys):
    out = tmp_path / "g.json"
    assert main(["layout", "generate", str(SPEC_DIR / "shadow_sensor_148.spec.json"), "-o", str(out)]) == 0
    assert load_layout(out).hash == load_layout("shadow_sensor_148").hash


def test_render_png_shows_region_colours(tmp_path, capsys):
    out = tmp_path / "r.png"
    assert main(["layout", "render", "shadow_sensor_148", "--png", str(out)]) == 0
    img = np.asarray(Image.open(out).convert("RGB")).astype(int)
    assert img.shape[0] > 500 and img.shape[1] > 1000
    # tab20's first colour (palm region) is drawn, and the hand (not just background) fills the panels
    blue = np.all(np.abs(img - [31, 119, 180]) < 12, axis=-1)
    assert blue.sum() > 200
    assert (img.sum(-1) < 700).mean() > 0.1
