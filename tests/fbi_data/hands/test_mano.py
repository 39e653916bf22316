import os
import pickle
import sys
import types

import numpy as np
import pytest
import scipy.sparse
import torch
from scipy.spatial.transform import Rotation

from fbi_data.hands import get_hand
from fbi_data.hands.mano import (
    DEFAULT_FILE,
    PARENTS,
    ManoHand,
    ManoModel,
    build_default_model,
    default_model,
    load_mano_pkl,
    mano_forward,
)


def _synthetic_arrays(seed=0, V=60, posedirs=True):
    """A random model in the official MANO_RIGHT.pkl layout."""
    rng = np.random.default_rng(seed)
    J = rng.normal(scale=0.05, size=(16, 3))
    owner = rng.integers(0, 16, size=V)
    v = J[owner] + rng.normal(scale=0.01, size=(V, 3))
    w = np.zeros((V, 16))
    w[np.arange(V), owner] = rng.uniform(0.5, 1.0, V)
    second = np.where(PARENTS[owner] >= 0, PARENTS[owner], owner)
    w[np.arange(V), second] += 1 - w[np.arange(V), owner]  # blend with the parent joint
    jreg = rng.uniform(0, 1, (16, V)) * (rng.uniform(size=(16, V)) < 0.2)
    jreg[np.arange(16), np.arange(16)] += 0.1
    jreg /= jreg.sum(1, keepdims=True)
    return {
        "v_template": v,
        "f": rng.integers(0, V, size=(40, 3)).astype(np.uint32),
        "J_regressor": scipy.sparse.csc_matrix(jreg),
        "weights": w,
        "kintree_table": np.stack([np.where(PARENTS < 0, 4294967295, PARENTS), np.arange(16)]).astype(np.int64),
        "posedirs": rng.normal(scale=1e-3, size=(V, 3, 135)) * posedirs,
        "shapedirs": rng.normal(scale=1e-3, size=(V, 3, 10)),
        "bs_style": "lbs",
    }


def _reference_lbs(a, pose, betas):
    """Plain numpy MANO: independent of the torch implementation (scipy rotations, explicit loops)."""
    jreg = a["J_regressor"].toarray()
    v_shaped = a["v_template"] + a["shapedirs"] @ betas
    J = jreg @ v_shaped
    R = Rotation.from_rotvec(pose).as_matrix()
    feat = np.concatenate([(R[k] - np.eye(3)).ravel() for k in range(1, 16)])
    v_posed = v_shaped + a["posedirs"] @ feat
    G = []
    for k in range(16):
        local = np.eye(4)
        local[:3, :3] = R[k]
        local[:3, 3] = J[k] - (J[PARENTS[k]] if PARENTS[k] >= 0 else 0)
        G.append(local if PARENTS[k] < 0 else G[PARENTS[k]] @ local)
    out = np.zeros_like(v_posed)
    for i in range(len(v_posed)):
        for k in range(16):
            p = G[k] @ np.append(v_posed[i] - J[k], 1.0)
            out[i] += a["weights"][i, k] * p[:3]
    return out, np.array([g[:3, 3] for g in G])


@pytest.fixture(scope="module")
def chumpy_pickle(tmp_path_factory):
    """A MANO_RIGHT.pkl look-alike: chumpy objects for the dense arrays, scipy sparse J_regressor."""
    arrays = _synthetic_arrays()
    ch_mod = types.ModuleType("chumpy.ch")

    class Ch:  # stands for chumpy.ch.Ch; pickled by reference to its module path
        pass

    Ch.__module__, Ch.__qualname__ = "chumpy.ch", "Ch"
    ch_mod.Ch = Ch
    sys.modules["chumpy"], sys.modules["chumpy.ch"] = types.ModuleType("chumpy"), ch_mod
    try:
        data = dict(arrays)
        for key in ("v_template", "weights", "posedirs", "shapedirs"):
            obj = Ch()
            obj.__dict__.update(x=arrays[key], _dirty_vars=set())
            data[key] = obj
        path = tmp_path_factory.mktemp("mano") / "MANO_RIGHT.pkl"
        path.write_bytes(pickle.dumps(data, protocol=2))
    finally:
        del sys.modules["chumpy"], sys.modules["chumpy.ch"]
    return path, arrays


def test_official_layout_loads_without_chumpy(chumpy_pickle):
    path, arrays = chumpy_pickle
    assert "chumpy" not in sys.modules
    model = load_mano_pkl(path)
    np.testing.assert_array_equal(model.v_template, arrays["v_template"])
    np.testing.assert_array_equal(model.J_regressor, arrays["J_regressor"].toarray())
    assert model.f.dtype == np.int64 and model.posedirs.shape == (60, 3, 135)
    np.testing.assert_array_equal(model.parents, PARENTS)


def test_zero_pose_is_template_plus_shape_blend(chumpy_pickle):
    path, a = chumpy_pickle
    model = load_mano_pkl(path)
    betas = np.linspace(-2, 2, 10)
    v, J, _ = mano_forward(model, torch.zeros(2, 16, 3, dtype=torch.float64), torch.as_tensor(betas))
    expected = a["v_template"] + a["shapedirs"] @ betas
    np.testing.assert_allclose(v[0].numpy(), expected, atol=1e-12)
    np.testing.assert_allclose(J[1].numpy(), a["J_regressor"].toarray() @ expected, atol=1e-12)


def test_matches_numpy_reference_batched(chumpy_pickle):
    path, a = chumpy_pickle
    model = load_mano_pkl(path)
    rng = np.random.default_rng(1)
    pose = rng.normal(scale=0.5, size=(3, 16, 3))
    betas = rng.normal(size=10)
    v, J, G = mano_forward(model, torch.as_tensor(pose), torch.as_tensor(betas))
    assert v.shape == (3, 60, 3) and J.shape == (3, 16, 3) and G.shape == (3, 16, 4, 4)
    for t in range(3):
        ref_v, ref_j = _reference_lbs(a, pose[t], betas)
        np.testing.assert_allclose(v[t].numpy(), ref_v, atol=1e-10)
        np.testing.assert_allclose(J[t].numpy(), ref_j, atol=1e-10)
    v48, _, _ = mano_forward(model, torch.as_tensor(pose.reshape(3, 48)), torch.as_tensor(betas))
    np.testing.assert_allclose(v48.numpy(), v.numpy())


def test_one_joint_moves_only_its_skinned_vertices():
    model = ManoModel.from_arrays(_synthetic_arrays(seed=3, posedirs=False))
    k = 5  # middle2: moves middle2 and middle3
    pose = torch.zeros(1, 16, 3, dtype=torch.float64)
    pose[0, k] = torch.tensor([0.0, 0.0, 0.8])
    v0 = mano_forward(model, torch.zeros_like(pose))[0][0].numpy()
    v1 = mano_forward(model, pose)[0][0].numpy()
    moved = np.linalg.norm(v1 - v0, axis=1) > 1e-12
    skinned = model.weights[:, [5, 6]].sum(1) > 0
    np.testing.assert_array_equal(moved, skinned)
    assert skinned.any() and (~skinned).any()


def test_bad_files_give_clear_errors(tmp_path):
    p = tmp_path / "x.pkl"
    p.write_bytes(b"not a pickle")
    with pytest.raises(ValueError, match="x.pkl"):
        load_mano_pkl(p)
    a = _synthetic_arrays()
    del a["weights"]
    p.write_bytes(pickle.dumps(a))
    with pytest.raises(ValueError, match="weights"):
        load_mano_pkl(p)
    with pytest.raises(FileNotFoundError):
        load_mano_pkl(tmp_path / "missing.pkl")




@pytest.mark.parametrize("where", ["top", "inside_an_array_field"])
def test_a_pickle_that_would_run_code_is_refused_naming_file_and_class(tmp_path, where, runs_code):
    marker = tmp_path / "ran"
    a = _synthetic_arrays()
    payload = runs_code(marker) if where == "top" else {**a, "weights": runs_code(marker)}
    p = tmp_path / "MANO_RIGHT.pkl"
    p.write_bytes(pickle.dumps(payload, protocol=2))
    with pytest.raises(ValueError) as info:
        load_mano_pkl(p)
    message = str(info.value)
    assert message.startswith(f"{p}: ") and f"{os.system.__module__}.system" in message and "\n" not in message
    assert not marker.exists()
    with pytest.raises(ValueError, match="system"):
        get_hand(str(p))  # the path every --hand / hand attribute takes
    assert not marker.exists()


@pytest.mark.parametrize("protocol", [0, 2, pickle.HIGHEST_PROTOCOL])
def test_the_allow_list_reads_plain_numpy_and_scipy_pickles_of_every_protocol(tmp_path, protocol):
    a = _synthetic_arrays(seed=4)
    a["J_regressor"] = scipy.sparse.csr_matrix(a["J_regressor"]) if protocol else a["J_regressor"]
    p = tmp_path / f"p{protocol}.pkl"
    p.write_bytes(pickle.dumps(a, protocol=protocol))
    model = load_mano_pkl(p)
    np.testing.assert_array_equal(model.J_regressor, a["J_regressor"].toarray())
    np.testing.assert_array_equal(model.shapedirs, a["shapedirs"])


def test_the_embedded_default_model_still_loads():
    hand = get_hand("mano")
    assert len(hand.joint_names) == 48 and hand.faces.shape[1] == 3


def test_default_model_is_deterministic_and_hand_sized():
    built = build_default_model()
    shipped = default_model()
    for k in ("v_template", "f", "J_regressor", "weights", "shapedirs"):
        np.testing.assert_allclose(getattr(built, k), getattr(shipped, k), atol=1e-12, err_msg=f"{DEFAULT_FILE} is stale: {k}")
    v = shipped.v_template
    J = shipped.J_regressor @ v
    assert 0.17 < v[:, 0].max() - v[:, 0].min() < 0.23  # wrist to middle fingertip, adult hand
    palm = v[shipped.weights[:, 0] > 0.99]
    assert 0.075 < np.ptp(palm[:, 2]) < 0.1  # palm breadth
    assert 0.05 < J[7, 2] - J[1, 2] < 0.065  # index to little finger knuckle
    np.testing.assert_allclose(shipped.weights.sum(1), 1.0)
    np.testing.assert_allclose(shipped.J_regressor.sum(1), 1.0)
    np.testing.assert_array_equal(shipped.parents, PARENTS)
    # joints sit inside the mesh: the middle finger's joints on the finger axis
    np.testing.assert_allclose(J[4:7, 1:], np.tile(J[4, 1:], (3, 1)), atol=1e-6)


def test_mano_hand_keypoints_follow_the_mesh():
    hand = get_hand("mano")
    assert isinstance(hand, ManoHand) and len(hand.joint_names) == 48 and hand.joint_names[3] == "index1_x"
    from fbi_data.layouts.format import load_layout
    from fbi_data.layouts.posing import keypoints_world

    layout = load_layout("mano_468")
    rest = np.zeros((1, 16, 3))
    kp, n = hand.keypoints(layout, rest)
    kp_rigid, n_rigid = keypoints_world(layout, hand.link_transforms(None))
    np.testing.assert_allclose(kp[0].numpy(), kp_rigid, atol=2e-4)
    assert np.mean(np.einsum("kc,kc->k", n[0].numpy(), n_rigid)) > 0.95
    pose = hand.readable_pose(0.5).reshape(1, 16, 3)
    kp1, _ = hand.keypoints(layout, pose)
    tips = np.array(layout.link_names)[layout.kp_link] == "middle3"
    assert np.linalg.norm(kp1[0, tips] - kp[0, tips], axis=1).min() > 0.01  # curled fingertips moved
    palm = np.array(layout.link_names)[layout.kp_link] == "wrist"
    assert np.linalg.norm(kp1[0, palm] - kp[0, palm], axis=1).max() < 0.01  # the palm's interior stays


@pytest.mark.parametrize("device", ["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
def test_forward_runs_on_device(device):
    model = default_model()
    pose = torch.as_tensor(ManoHand(model).readable_pose(0.5).reshape(1, 16, 3)).repeat(4, 1, 1)
    v_cpu = mano_forward(model, pose)[0]
    v_dev, j_dev, _ = mano_forward(model, pose.to(device, torch.float32))
    assert v_dev.device.type == device and v_dev.dtype == torch.float32 and j_dev.shape == (4, 16, 3)
    np.testing.assert_allclose(v_dev.cpu().numpy(), v_cpu.numpy(), atol=1e-5)
