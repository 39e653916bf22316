"""``fbi-data layout auto``: dense layouts from any hand's geometry, compared with the hand-written ones."""

from __future__ import annotations

import numpy as np
import pytest

from fbi_data.cli import main
from fbi_data.hands import get_hand
from fbi_data.layouts.auto import auto_layout, contact_sides, coverage
from fbi_data.layouts.format import load_layout
from fbi_data.layouts.generate import generate_layout
from fbi_data.layouts.spec import spec_from_json
from fbi_data.layouts.validate import SURFACE_TOL, validate_layout


@pytest.fixture(scope="module")
def auto_layouts():
    """Palm-side layouts (``sides="contact"``), the kind the hand-written ones are."""
    return {h: auto_layout(h, 0.004, sides="contact") for h in ("shadow", "allegro")}


@pytest.mark.parametrize(("hand", "written"), [("shadow", "shadow_456"), ("allegro", "allegro_558")])
def test_auto_layout_validates_and_covers_the_hand_written_one(auto_layouts, hand, written):
    auto, ref = auto_layouts[hand], load_layout(written)
    rep = validate_layout(auto)
    assert rep.ok, rep.errors[:3]
    assert rep.max_surface_error < SURFACE_TOL
    assert np.min(rep.nn_spacing) >= auto.min_spacing == pytest.approx(0.0036)
    # every link the hand-written layout covers is covered, and nearly all its keypoints have an
    # automatic one within the pitch
    assert set(ref.link_names) <= set(auto.link_names)
    assert coverage(auto, ref, 0.004) >= 0.95
    assert ref.num_keypoints < auto.num_keypoints < 4 * ref.num_keypoints


def test_keypoints_face_the_grasp(auto_layouts):
    # normals agree with each link's contact-facing side, and fingertip pads face the palm side
    hand = get_hand("shadow")
    L = auto_layouts["shadow"]
    sides = contact_sides(hand, L.link_names)
    for i, n in enumerate(L.link_names):
        assert np.mean(L.kp_normal_link[L.kp_link == i] @ sides[n]) > 0.6, n
    ff = L.link_names.index("robot0:ffdistal")
    assert np.mean(L.kp_normal_link[L.kp_link == ff] @ np.array([0.0, -1.0, 0.0])) > 0.6  # Shadow's finger pads face -y


def test_the_embedded_spec_regenerates_the_layout(auto_layouts):
    L = auto_layouts["allegro"]
    again = generate_layout(spec_from_json(L.spec), get_hand("allegro"))
    assert again.hash == L.hash


def test_links_option_and_errors(tmp_path, capsys):
    out = tmp_path / "a.json"
    assert main(["layout", "auto", "--hand", "allegro", "--links", "ff_distal,th_distal", "--pitch", "0.003", "--out", str(out)]) == 0
    L = load_layout(out)
    assert sorted(L.link_names) == ["ff_distal", "th_distal"]
    assert main(["layout", "auto", "--hand", "allegro", "--out", str(out)]) == 1
    assert "exists; pass --overwrite" in capsys.readouterr().err
    assert main(["layout", "auto", "--hand", "allegro", "--links", "nope", "--out", str(tmp_path / "b.json")]) == 1
    err = capsys.readouterr().err.strip()
    assert "no link(s) nope" in err and "ff_distal" in err and len(err.splitlines()) == 1
    with pytest.raises(SystemExit) as exc:  # an argument error: argparse's exit 2, one line naming the option
        main(["layout", "auto", "--hand", "allegro", "--palm-normal", "1,0", "--out", str(tmp_path / "c.json")])
    assert exc.value.code == 2 and "--palm-normal" in capsys.readouterr().err
    assert not (tmp_path / "b.json").exists() and not (tmp_path / "c.json").exists()


def test_user_hand_gets_a_layout_on_every_link(user_hand_file):
    L = auto_layout(str(user_hand_file), 0.004)
    hand = get_hand(str(user_hand_file))
    assert set(L.link_names) == set(hand.link_names)
    assert validate_layout(L, hand).ok
    # its palm faces -y in the file: the palm's first region (its contact-facing side) faces -y
    palm = [r for r in L.regions if r["link"] == "mount"][0]
    assert palm["name"] == "mount" and np.dot(palm["side"], [0.0, -1.0, 0.0]) > 0.95


def test_by_default_every_side_of_every_link_gets_keypoints():
    # the default covers each link's whole collision surface: keypoints face every way, the contact-facing
    # side first, no two closer than the layout's min_spacing where two faces' grids meet
    hand = get_hand("allegro")
    L = auto_layout("allegro", 0.004)
    side = auto_layout("allegro", 0.004, sides="contact")
    rep = validate_layout(L)
    assert rep.ok and np.min(rep.nn_spacing) >= L.min_spacing
    assert L.num_keypoints > 2 * side.num_keypoints
    sides = contact_sides(hand, L.link_names)
    for i, n in enumerate(L.link_names):
        facing = L.kp_normal_link[L.kp_link == i] @ sides[n]
        assert facing.max() > 0.7 and facing.min() < -0.7, n  # the pad and the back
    assert coverage(L, side, 0.004) >= 0.99  # and it covers the palm-side layout's points


@pytest.mark.parametrize("pitch", [0.002, 0.004])
def test_the_editor_sizes_its_discs_by_the_layouts_spacing(user_hand_file, pitch):
    # a small hand's fine grid gets small discs: the editor's disc and click sizes are in units of this
    from fbi_data.layouts.editor import keypoint_spacing

    L = auto_layout(str(user_hand_file), pitch, links=["index_distal", "mount"], sides="contact")
    assert keypoint_spacing(L) == pytest.approx(pitch, rel=0.1)
