import numpy as np

from fbi_data.hands import get_hand
from fbi_data.layouts.format import load_layout
from fbi_data.layouts.sparse import sparse_from_dense


def test_shadow_has_24_contact_links(shadow, shadow_456):
    sp = sparse_from_dense(shadow_456, shadow)
    assert len(sp.link_names) == 24
    assert "robot0:forearm" not in sp.link_names and "robot0:palm" in sp.link_names
    assert sp.kp_to_link.shape == (456,)
    assert [sp.link_names[i] for i in sp.kp_to_link[:3]] == [shadow_456.link_names[i] for i in shadow_456.kp_link[:3]]


def test_reduce_is_per_link_max(shadow, shadow_456):
    sp = sparse_from_dense(shadow_456, shadow)
    vals = np.zeros((2, 456))
    k = int(np.flatnonzero(np.array(shadow_456.link_names)[shadow_456.kp_link] == "robot0:ffdistal")[3])
    vals[1, k] = 1.0
    out = sp.reduce(vals)
    assert out.shape == (2, 24)
    assert out[0].sum() == 0 and out[1, sp.link_names.index("robot0:ffdistal")] == 1 and out[1].sum() == 1


def test_sparse_for_other_hands():
    allegro = sparse_from_dense(load_layout("allegro_558"))
    assert len(allegro.link_names) == 17  # 16 jointed links + the palm (fixed root with keypoints)
    mano = sparse_from_dense(load_layout("mano_468"))
    assert len(mano.link_names) == 16
    assert get_hand("allegro").contact_links[0] == "ff_base"
