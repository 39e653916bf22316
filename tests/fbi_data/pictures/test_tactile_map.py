"""The per-link tactile map: every keypoint of every shipped layout visible, inside its link's labelled cell."""

import numpy as np
import pytest
from scipy.spatial.distance import pdist, squareform

from fbi_data.layouts.format import load_layout
from fbi_data.pictures.tactile_map import NO_CONTACT, OBJECT, force_colors, tactile_map


@pytest.mark.parametrize("name", ["shadow_456", "shadow_sensor_148", "allegro_558", "mano_468"])
def test_every_keypoint_has_its_own_disc_inside_its_links_cell(name):
    layout = load_layout(name)
    tmap = tactile_map(layout)
    assert tmap.xy.shape == (layout.num_keypoints, 2)
    d = squareform(pdist(tmap.xy))
    np.fill_diagonal(d, np.inf)
    assert (d >= tmap.radius[:, None] + tmap.radius[None, :]).all()  # no two discs overlap
    assert tmap.radius.min() > 0.5e-3  # m on the map: each disc is large enough to see
    assert len(tmap.cells) == len(np.unique(layout.kp_link))
    boxes = np.array([c[1:] for c in tmap.cells])
    for i, a in enumerate(boxes):  # the links' cells are disjoint
        for b in boxes[i + 1:]:
            assert a[2] <= b[0] or b[2] <= a[0] or a[3] <= b[1] or b[3] <= a[1]
    inside = [(boxes[:, 0] - 1e-9 <= x) & (x <= boxes[:, 2] + 1e-9) & (boxes[:, 1] - 1e-9 <= y) & (y <= boxes[:, 3] + 1e-9)
              for x, y in tmap.xy]
    assert all(m.sum() == 1 for m in inside)


def test_the_shadow_thumb_keypoints_are_all_apart():
    layout = load_layout("shadow_456")
    thumb = np.isin(layout.kp_link, [i for i, n in enumerate(layout.link_names) if "th" in n.split(":")[-1][:2]])
    assert thumb.sum() == 24
    assert pdist(tactile_map(layout).xy[thumb]).min() > 2e-3  # were ~8 dots on the old projected map


def test_force_colours_separate_no_contact_light_contact_and_the_object():
    rgb = force_colors(np.array([0.0, 0.01, 2.0]), np.array([0, 1, 1]), vmax=2.0)
    assert np.allclose(rgb[0], NO_CONTACT)
    for contact in rgb[1:]:
        assert np.linalg.norm(contact - NO_CONTACT) > 0.5 and np.linalg.norm(contact - OBJECT) > 0.5
    assert np.linalg.norm(rgb[1] - rgb[2]) > 0.5  # light and strong contact differ


def test_finger_columns_are_named_as_the_replay_summary_names_them():
    # the hand's own groups (Shadow: index, not ff), the names the replay's contact table prints
    from fbi_data.hands import get_hand

    hand = get_hand("shadow")
    tmap = tactile_map(load_layout("shadow_456"), hand)
    names = {label for label, _, _ in tmap.columns}
    assert names == {hand.link_groups[n] for n in load_layout("shadow_456").link_names} - {"palm"}
    assert {"index", "middle", "ring", "little", "thumb"} <= names
