"""Session fixtures for fbi_learn: a tiny but structurally real ``fbi-dataset`` store.

``make_tiny_store`` follows docs/dataset-format.md (keys, shapes, dtypes, root
attributes, Blosc zstd 3 shuffle, chunks of 100 frames, Zarr format 2). Content is
synthetic but learnable: four "finger links" of keypoints move up and down with the
state, a sphere moves through them, a keypoint is in contact when it is within 4 mm of
the sphere surface, and the action is the next state. The lead can swap it for a store
written by ``fbi-data replay`` from the example trajectories.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import numcodecs
import numpy as np
import pytest
import zarr

N_LINKS, KP_PER_LINK, STATE_DIM = 4, 6, 6
RADIUS, MARGIN = 0.025, 0.004


def _sphere(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return RADIUS * v / np.linalg.norm(v, axis=1, keepdims=True)


def make_tiny_store(path: str | Path, n_episodes: int = 8, frames: int = 30, n_points: int = 96,
                    n_goal: int = 16, seed: int = 0, zarr_format: int = 2) -> Path:
    """Write a synthetic ``fbi-dataset`` v1 store at ``path`` and return the path."""
    rng = np.random.default_rng(seed)
    k = N_LINKS * KP_PER_LINK
    # link i: keypoints along y at x = 0.03 i, heights driven by state[:, i]
    kp_base = np.array([[0.03 * i, 0.01 * j, 0.0] for i in range(N_LINKS) for j in range(KP_PER_LINK)], np.float32)
    keypoint_link = np.repeat(np.arange(N_LINKS), KP_PER_LINK)
    cols: dict[str, list[np.ndarray]] = {key: [] for key in (
        "point_cloud", "point_segment", "point_flow", "keypoints", "tactile", "tactile_force", "tactile_link",
        "state", "action", "goal_point_cloud", "object_pose")}
    for _ in range(n_episodes):
        tt = np.arange(frames + 1, dtype=np.float32)
        phase = rng.uniform(0, 2 * np.pi, STATE_DIM)
        state = 0.5 * np.sin(0.25 * tt[:, None] + phase[None]).astype(np.float32)  # (T+1, J) rad
        start = np.array([rng.uniform(-0.02, 0.04), rng.uniform(-0.01, 0.06), 0.0])
        vel = np.array([rng.uniform(0.002, 0.004), rng.uniform(-0.001, 0.001), 0.0])
        centre = (start[None] + vel[None] * tt[:, None]).astype(np.float32)
        centre[:, 2] = 0.005  # sphere top at z = 0.03 m: the fingers dip into it
        kp = kp_base[None] + np.zeros((frames + 1, 1, 3), np.float32)
        kp[:, :, 2] = 0.02 + 0.02 * state[:, keypoint_link]  # z in [0.01, 0.03] m
        n_obj, n_hand = n_points // 2, n_points // 4
        n_tab = n_points - n_obj - n_hand
        for t in range(frames):
            surf = _sphere(rng, n_obj)
            obj = centre[t] + surf
            hand_kp = rng.integers(0, k, n_hand)
            hand = kp[t, hand_kp] + rng.normal(scale=0.002, size=(n_hand, 3))
            tab = np.c_[rng.uniform(-0.05, 0.15, n_tab), rng.uniform(-0.05, 0.1, n_tab), np.full(n_tab, -0.04)]
            cloud = np.concatenate([obj, hand, tab]).astype(np.float32)
            last = t == frames - 1
            flow = np.concatenate([np.repeat(centre[t + 1][None] - centre[t][None], n_obj, 0),
                                   kp[t + 1, hand_kp] - kp[t, hand_kp], np.zeros((n_tab, 3))])
            dist = np.linalg.norm(kp[t] - centre[t][None], axis=1) - RADIUS
            force = np.clip(MARGIN - dist, 0, None) * 500.0  # N
            contact = (dist < MARGIN).astype(np.uint8)
            cols["point_cloud"].append(cloud)
            cols["point_segment"].append(np.concatenate([np.zeros(n_obj), 1 + keypoint_link[hand_kp],
                                                         -np.ones(n_tab)]).astype(np.int16))
            cols["point_flow"].append((0.0 if last else 1.0) * flow.astype(np.float32))
            cols["keypoints"].append(kp[t])
            cols["tactile"].append(contact)
            cols["tactile_force"].append(force.astype(np.float32))
            cols["tactile_link"].append(np.array([contact[keypoint_link == i].max() for i in range(N_LINKS)], np.uint8))
            cols["state"].append(state[t])
            cols["action"].append(state[min(t + 1, frames - 1)])
            cols["goal_point_cloud"].append((centre[-1] + _sphere(rng, n_goal)).astype(np.float32))
            cols["object_pose"].append(np.r_[centre[t], 1.0, 0.0, 0.0, 0.0].astype(np.float32))
    path = Path(path)
    root = zarr.open_group(str(path), mode="w", zarr_format=zarr_format)
    compressor = numcodecs.Blosc(cname="zstd", clevel=3, shuffle=numcodecs.Blosc.SHUFFLE)
    codec = {"compressor": compressor} if zarr_format == 2 else {}
    data = root.require_group("data")
    for key, frames_list in cols.items():
        arr = np.stack(frames_list)
        data.create_array(key, data=arr, chunks=(100, *arr.shape[1:]), **codec)
    ends = np.arange(1, n_episodes + 1, dtype=np.int64) * frames
    root.require_group("meta").create_array("episode_ends", data=ends, chunks=(max(n_episodes, 1),), **codec)
    root.attrs.update({
        "format": "fbi-dataset", "format_version": 1, "toolkit_version": "0.1.0", "hand": "synthetic",
        "layout_name": "tiny", "layout_hash": "0", "link_names": [f"link{i}" for i in range(N_LINKS)],
        "keypoint_link": keypoint_link.tolist(), "contact": {"threshold_n": 0.0}, "cameras": [],
        "num_points": n_points, "control_hz": 25.0, "source_file": "synthetic", "source_sha256": "0",
        "episode_names": [f"episode_{i}" for i in range(n_episodes)], "complete": True})
    return path


@pytest.fixture(scope="session")
def tiny_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_tiny_store(tmp_path_factory.mktemp("fbi_learn") / "tiny.zarr")


#: --set overrides that make both models small enough for CPU tests.
TINY = [
    "train.batch_size=8", "train.lr=1e-3", "train.warmup_steps=5", "train.log_every=5", "train.val_every=1000",
    "train.val_batches=1", "train.ckpt_every=1000",
    "policy.unet_dims=[16,32]", "policy.point_hidden=[16,16,32]", "policy.visual_out=16", "policy.tactile_out=16",
    "policy.tactile_hidden=[16,16,16]", "policy.state_hidden=[16,16]", "policy.state_out=16",
    "policy.embed_dim=16", "policy.fusion_tokens=2", "policy.fusion_heads=2", "policy.n_groups=4",
    "flow2tactile.flow_width=16", "flow2tactile.embed_dim=16", "flow2tactile.search_dim=16",
    "flow2tactile.search_heads=2", "flow2tactile.flow_knn=8", "flow2tactile.search_knn=8",
]


@contextlib.contextmanager
def _one_torch_thread():
    """Tiny CPU ops run far faster on one thread than on two contended ones (10x on a loaded 2-core VM)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@pytest.fixture(scope="module", autouse=True)
def _torch_threads_for_module():
    """One torch thread for the tests of this folder only (restored after each module)."""
    with _one_torch_thread():
        yield


def _fit(store: Path, out: Path, model: str, steps: int, extra: list[str] | None = None) -> Path:
    from fbi_learn.config import make_config
    from fbi_learn.train import fit

    cfg = make_config(None, TINY + [f"train.steps={steps}"] + (extra or []), model=model)
    with _one_torch_thread():  # session fixtures are set up before the module fixture
        return fit(store, out, cfg, progress=False)


@pytest.fixture(scope="session")
def f2t_run(tiny_store: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _fit(tiny_store, tmp_path_factory.mktemp("runs") / "f2t", "flow2tactile", 40)


@pytest.fixture(scope="session")
def policy_run(tiny_store: Path, f2t_run: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A policy whose vision-only mode takes its tactile from ``f2t_run``."""
    return _fit(tiny_store, tmp_path_factory.mktemp("runs") / "policy", "policy", 40,
                [f"policy.flow2tactile_run={f2t_run}"])


@pytest.fixture(scope="session")
def store_factory():
    """``make_tiny_store`` itself, for tests that need a store of their own."""
    return make_tiny_store


@pytest.fixture(scope="session")
def fit_tiny():
    """``fit_tiny(store, out, model, steps, extra_overrides)`` with the TINY sizes."""
    return _fit


@pytest.fixture(scope="session")
def tiny_batch(tiny_store: Path):
    """(store, train dataset, fitted normaliser, a raw batch of 6 windows) over all keys."""
    import numpy as np

    from fbi_learn.dataset import WindowDataset, fit_normalizer, open_store

    keys = ("point_cloud", "point_segment", "point_flow", "keypoints", "tactile", "tactile_force", "tactile_link",
            "state", "action", "goal_point_cloud")
    store = open_store(tiny_store, keys)
    ds = WindowDataset(store, np.arange(6), horizon=16)
    return store, ds, fit_normalizer(ds), ds.batch(np.arange(0, 60, 10))


@pytest.fixture(scope="session")
def tiny_overrides() -> list[str]:
    return list(TINY)


@pytest.fixture(scope="session")
def replayed_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small store made by the real pipeline: 6 scripted cube episodes of 24 steps -> fbi-data replay
    (Shadow 456 keypoints, 96 points, 32 goal points, one small camera)."""
    from fbi_data.replay import ReplayConfig, replay
    from fbi_data.sim.rollout import RolloutConfig, rollout
    from fbi_data.vision import CameraConfig, VisionConfig

    root = tmp_path_factory.mktemp("replayed")
    traj = root / "rl.h5"
    rollout(RolloutConfig(object="cube", episodes=6, steps=24, seed=21), traj, progress=False)
    cam = CameraConfig(width=160, height=144, fx=126.0, fy=126.0, cx=80.0, cy=72.0)
    out = root / "data.zarr"
    replay(ReplayConfig(traj=traj, out=out, cameras=[cam], vision=VisionConfig(num_points=96, goal_points=32),
                        progress=False))
    return out
