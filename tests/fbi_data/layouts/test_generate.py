import collections
import dataclasses
import json

import numpy as np
import pytest

from fbi_data.layouts.format import SPEC_DIR, adopt_reference, list_layouts, load_layout, reference_difference
from fbi_data.layouts.generate import generate_layout
from fbi_data.layouts.generate import main as generate_main
from fbi_data.layouts.spec import load_spec, spec_from_json
from fbi_data.layouts.validate import SURFACE_TOL, validate_layout

FINGER_LINKS = [f"robot0:{f}{s}" for f in ("ff", "mf", "rf", "lf") for s in ("proximal", "middle", "distal")] + [
    "robot0:thproximal",
    "robot0:thdistal",
]


SPECS = sorted(p.name for p in SPEC_DIR.glob("*.spec.json"))


@pytest.mark.parametrize("spec", SPECS)
def test_shipped_files_are_what_their_specs_generate(spec):
    # Every shipped layout has a spec, and regenerating it on this machine, with whatever numpy /
    # trimesh / BLAS it has, gives back the shipped file's identity (the hash datasets record).
    shipped = load_layout(spec.removesuffix(".spec.json"))
    raw = generate_layout(load_spec(SPEC_DIR / spec))
    assert reference_difference(raw, shipped) is None, f"{spec}: regenerate with `fbi-data layout generate {SPEC_DIR / spec} --overwrite`"
    assert generate_layout(load_spec(SPEC_DIR / spec), reference=shipped).hash == shipped.hash


def test_every_shipped_layout_has_a_spec():
    assert sorted(f"{n}.spec.json" for n in list_layouts()) == SPECS


def _noisy(layout, scale, seed=0):
    rng = np.random.default_rng(seed)
    return dataclasses.replace(layout, kp_pos_link=layout.kp_pos_link + rng.uniform(-scale, scale, layout.kp_pos_link.shape))


def test_noise_below_tolerance_keeps_the_stored_hash(shadow_456):
    # 4e-8 m is the noise another library stack gave mano_468: enough to flip a 7th decimal ...
    noisy = _noisy(shadow_456, 4e-8)
    assert noisy.hash != shadow_456.hash
    # ... and regeneration against the stored file keeps its identity and values
    kept = adopt_reference(noisy, shadow_456)
    assert kept.hash == shadow_456.hash and np.array_equal(kept.kp_pos_link, shadow_456.kp_pos_link)


@pytest.mark.parametrize(("field", "delta", "message"), [("kp_pos_link", 5e-6, "pos"), ("kp_normal_link", 1e-4, "normal"),
                                                         ("kp_area", 1e-7, "area"), ("kp_uv", 5e-6, "uv")])
def test_a_real_change_is_not_taken_for_noise(shadow_456, field, delta, message):
    values = getattr(shadow_456, field).copy()
    values[17] += delta
    moved = dataclasses.replace(shadow_456, **{field: values})
    assert f"keypoints[17].{message}" in reference_difference(moved, shadow_456)
    assert adopt_reference(moved, shadow_456).hash != shadow_456.hash


def test_other_keypoints_or_spec_are_not_the_reference(shadow_456, sensor_148):
    assert "keypoints" in reference_difference(sensor_148, shadow_456)
    spec = json.loads(json.dumps(shadow_456.spec))
    spec["grids"][0]["cols"] += 1
    assert "spec.grids[0].cols" in reference_difference(dataclasses.replace(shadow_456, spec=spec), shadow_456)


@pytest.mark.parametrize("name", ["shadow_456", "mano_468"])
def test_hash_is_of_the_stored_values(tmp_path, name):
    # load -> save writes the shipped bytes back and keeps the hash: the hash needs no arithmetic
    # beyond parsing the file's decimals, so it is the same on every machine
    shipped = load_layout(name)
    path = shipped.save(tmp_path / f"{name}.json")
    assert path.read_bytes() == (SPEC_DIR.parent / f"{name}.json").read_bytes()
    assert load_layout(path).hash == shipped.hash == json.loads(path.read_text())["hash"]


def test_generate_command_leaves_a_reproduced_file_alone(tmp_path, capsys):
    spec_path = SPEC_DIR / "shadow_sensor_148.spec.json"
    out = tmp_path / "layout.json"
    out.write_bytes((SPEC_DIR.parent / "shadow_sensor_148.json").read_bytes())
    before = out.read_bytes()
    assert generate_main([str(spec_path), "-o", str(out)]) == 0
    assert "unchanged" in capsys.readouterr().out and out.read_bytes() == before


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
