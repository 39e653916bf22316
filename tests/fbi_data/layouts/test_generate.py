import collections
import json

import numpy as np
import pytest

from fbi_data.layouts.format import SPEC_DIR, load_layout
from fbi_data.layouts.generate import generate_layout
from fbi_data.layouts.spec import load_spec, spec_from_json
from fbi_data.layouts.validate import SURFACE_TOL, validate_layout

FINGER_LINKS = [f"robot0:{f}{s}" for f in ("ff", "mf", "rf", "lf") for s in ("proximal", "middle", "distal")] + [
    "robot0:thproximal",
    "robot0:thdistal",
]


@pytest.mark.parametrize("spec", sorted(p.name for p in SPEC_DIR.glob("*.spec.json")))
def test_shipped_files_are_what_their_specs_generate(spec):
    layout = generate_layout(load_spec(SPEC_DIR / spec))
    shipped = load_layout(layout.name)
    hint = f"regenerate with `fbi-data layout generate {SPEC_DIR / spec} --overwrite`"
    assert layout.hash == shipped.hash, f"{spec}: {hint}"


def test_shadow_456_counts(shadow_456):
    per_link = collections.Counter(shadow_456.link_names[i] for i in shadow_456.kp_link)
    assert shadow_456.num_keypoints == 456
    assert all(per_link[link] == 12 for link in FINGER_LINKS) and len(FINGER_LINKS) == 14
    assert per_link["robot0:palm"] + per_link["robot0:lfmetacarpal"] == 288
    assert len(np.unique(shadow_456.kp_region)) == 16


def test_sensor_148_counts(sensor_148):
    per_link = collections.Counter(sensor_148.link_names[i] for i in sensor_148.kp_link)
    assert sensor_148.num_keypoints == 148
    for f in ("ff", "mf", "rf", "lf"):
        assert (per_link[f"robot0:{f}distal"], per_link[f"robot0:{f}middle"], per_link[f"robot0:{f}proximal"]) == (8, 3, 6)
    assert per_link["robot0:thdistal"] == 8 and per_link["robot0:thproximal"] == 6
    assert "robot0:thmiddle" not in per_link
    assert per_link["robot0:palm"] + per_link["robot0:lfmetacarpal"] == 66
    assert len(np.unique(sensor_148.kp_region)) == 16


@pytest.mark.parametrize("name", ["shadow_456", "shadow_sensor_148", "allegro_558", "mano_468"])
def test_keypoints_on_surface_and_spaced(name):
    layout = load_layout(name)
    rep = validate_layout(layout)
    assert rep.ok, rep.errors[:5]
    assert rep.max_surface_error < SURFACE_TOL
    assert np.min(rep.nn_spacing) >= layout.min_spacing > 0


def test_keypoints_face_the_palm_side(shadow_456):
    # outward normals agree with each region's palm-side axis
    for r in shadow_456.regions:
        sel = shadow_456.kp_region == r["id"]
        side = np.zeros(3)
        axis = r["side"]
        side["xyz".index(axis[-1])] = -1.0 if axis.startswith("-") else 1.0
        assert np.mean(shadow_456.kp_normal_link[sel] @ side) > 0.6, r["name"]


def test_palm_grid_covers_the_palm_region(shadow_456):
    palm = next(r for r in shadow_456.regions if r["name"] == "palm")
    uv = shadow_456.kp_uv[shadow_456.kp_region == palm["id"]]
    w = palm["u_range"][1] - palm["u_range"][0]
    h = palm["v_range"][1] - palm["v_range"][0]
    assert np.ptp(uv[:, 0]) > 0.85 * w and np.ptp(uv[:, 1]) > 0.85 * h


def test_ray_miss_names_region(shadow):
    doc = json.loads((SPEC_DIR / "shadow_sensor_148.spec.json").read_text())
    spec = spec_from_json(doc, base_dir=SPEC_DIR)
    spec.region("palm").u_range = [-0.06, 0.06]  # far past the palm's edge
    with pytest.raises(ValueError, match="region 'palm'.*misses"):
        generate_layout(spec, shadow)


def test_spec_errors_name_the_field():
    with pytest.raises(ValueError, match="'rows'"):
        spec_from_json({"name": "x", "hand": "shadow", "regions": [{"id": 0, "name": "a", "link": "robot0:palm", "side": "-y", "u_axis": "x", "v_axis": "z"}],
                        "grids": [{"region": "a", "rows": -1, "cols": 2}]})
    with pytest.raises(ValueError, match="perpendicular"):
        spec_from_json({"name": "x", "hand": "shadow", "regions": [{"id": 0, "name": "a", "link": "robot0:palm", "side": "-y", "u_axis": "y", "v_axis": "z"}], "grids": []})
    with pytest.raises(ValueError, match="unknown region"):
        spec_from_json({"name": "x", "hand": "shadow", "regions": [], "grids": [{"region": "zz", "rows": 1, "cols": 1}]})


def test_grid_remove_and_add(shadow):
    doc = json.loads((SPEC_DIR / "shadow_sensor_148.spec.json").read_text())
    spec = spec_from_json(doc, base_dir=SPEC_DIR)
    g = spec.grid("ff_distal")
    g.remove = [[0, 0]]
    g.add_uv = [[0.008, 0.012]]
    L = generate_layout(spec, shadow)
    rid = spec.region("ff_distal").id
    uv = L.kp_uv[L.kp_region == rid]
    assert len(uv) == 8 and np.any(np.all(np.isclose(uv, [0.008, 0.012]), axis=1))
    assert validate_layout(L, shadow).ok
