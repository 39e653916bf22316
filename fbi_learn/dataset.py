"""Windows over an ``fbi-dataset`` Zarr store (format 2 or 3) for training and evaluation.

A window is anchored at frame t of an episode (t >= episode start + 1, so that t-1 and
the flow f(t-1 -> t) = ``point_flow[t-1]`` exist) and holds:

============== ================ ==========================================
key            shape            meaning
============== ================ ==========================================
state          (2, J) rad       s(t-1), s(t)
point_cloud    (2, Np, 3) m     P(t-1), P(t)
flow           (Np, 3) m        GT flow of the points of P(t-1) to frame t
keypoints      (2, K, 3) m      K(t-1), K(t) (known from the joint states)
tactile        (2, K)           binary contact R(t-1), R(t) (float 0/1)
tactile_force  (2, K) N         optional, continuous contact force
tactile_link   (2, L)           optional, link-wise binary contact
segment        (2, Np)          optional, body of each point of P(t-1), P(t) (0 = object; ``point_segment``)
goal           (Ng, 3) m        goal cloud at frame t
object_pose    (7,) m, wxyz     optional (``policy.object_goal_truth``), the object's true pose at t
goal_pose      (7,) m, wxyz     optional, likewise its goal pose
action         (H, A)           a(t-1) ... a(t+H-2), the last action repeated past the end
frame          ()               global index of t
============== ================ ==========================================

Actions follow diffusion_policy / DP3 with 2 observation steps: the horizon starts at
t-1 and the executed actions are ``action[1 : 1 + n_action_steps]``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import zarr

from fbi_data.dataset.format import READABLE_VERSIONS, DatasetError
from fbi_data.dataset.reader import DatasetReader

from .normalize import MinMaxNormalizer

#: store key (under data/) -> window key
_WINDOW_KEY = {
    "state": "state",
    "point_cloud": "point_cloud",
    "point_flow": "flow",
    "keypoints": "keypoints",
    "tactile": "tactile",
    "tactile_force": "tactile_force",
    "tactile_link": "tactile_link",
    "point_segment": "segment",
    "goal_point_cloud": "goal",
    "action": "action",
    "object_pose": "object_pose",
    "goal_pose": "goal_pose",
}
#: window keys that are not observations: the closed loop never gives them to a policy
PRIVILEGED_KEYS = ("action", "object_pose", "goal_pose")


#: keys a window holds at both observation frames (t-1, t)
PAIR_KEYS = ("state", "point_cloud", "point_segment", "keypoints", "tactile", "tactile_force", "tactile_link")


def required_keys(model: str, tactile: str = "tactile", object_segment: bool = False, poses: bool = False
                  ) -> tuple[str, ...]:
    """Store keys under ``data/`` that ``model`` needs (policy: plus its tactile input; both: plus
    ``point_segment`` with ``object_segment``: Flow2Tactile's ``rigid_object_flow``, the policy's
    ``uses_segment``; the policy: plus ``object_pose`` and ``goal_pose`` with ``poses``, its
    ``object_goal_truth``)."""
    if model == "flow2tactile":
        return ("point_cloud", "point_flow", "keypoints", "tactile") + (("point_segment",) if object_segment else ())
    keys = ("state", "action", "point_cloud", "goal_point_cloud")
    return keys + ((tactile,) if tactile != "none" else ()) + (("point_segment",) if object_segment else ()) \
        + (("object_pose", "goal_pose") if poses else ())


@dataclass
class ReplayStore:
    """The complete episodes of a store, the needed arrays loaded into memory.

    arrays: store key -> (T, ...) numpy array (T = ``episode_ends[-1]``).
    episode_ends: (E,) exclusive cumulative ends.
    """

    path: str
    arrays: dict[str, np.ndarray]
    episode_ends: np.ndarray
    attrs: dict

    @property
    def n_episodes(self) -> int:
        return len(self.episode_ends)

    def episode_range(self, e: int) -> tuple[int, int]:
        start = 0 if e == 0 else int(self.episode_ends[e - 1])
        return start, int(self.episode_ends[e])


def open_store(path: str | Path, keys: tuple[str, ...], optional: tuple[str, ...] = ()) -> ReplayStore:
    """Open a store and load ``data/<key>`` for ``keys`` (ValueError naming store and key) and for
    those of ``optional`` that it holds."""
    path = str(path)
    if not Path(path).exists():
        raise ValueError(f"dataset {path} does not exist")
    try:
        root = zarr.open_group(path, mode="r")
    except Exception as e:  # zarr raises several types for a non-store folder
        raise ValueError(f"dataset {path} is not a Zarr store: {e}") from None
    attrs = dict(root.attrs)
    version = attrs.get("format_version", 1)
    if attrs.get("format", "fbi-dataset") != "fbi-dataset" or version not in READABLE_VERSIONS:
        raise ValueError(f"dataset {path}: unsupported format {attrs.get('format')!r} version {version}")
    if attrs.get("complete", True) is False:  # a store without the attribute (DP3's) is taken as it is
        raise ValueError(f"dataset {path} is incomplete (its replay was interrupted, or is still running): finish it "
                         f"with fbi-data replay --traj {attrs.get('source_file', 'SOURCE.h5')} --out {path} --resume")
    _refuse_damaged(path, attrs)
    try:
        ends = np.asarray(root["meta/episode_ends"][:], np.int64)
    except KeyError:
        raise ValueError(f"dataset {path} lacks required key 'meta/episode_ends'") from None
    if ends.size == 0:
        raise ValueError(f"dataset {path} holds no complete episode (meta/episode_ends is empty)")
    if np.any(np.diff(ends) <= 0) or ends[0] <= 0:
        raise ValueError(f"dataset {path}: 'meta/episode_ends' is not strictly increasing and positive (damaged): "
                         f"run fbi-data verify {path}")
    n = int(ends[-1])
    arrays = {}
    for k in keys + tuple(k for k in optional if k not in keys and f"data/{k}" in root):
        try:
            arr = root[f"data/{k}"]
        except KeyError:
            raise ValueError(f"dataset {path} lacks required key 'data/{k}'") from None
        if arr.shape[0] < n:
            raise ValueError(f"dataset {path}: 'data/{k}' has {arr.shape[0]} frames, episode_ends needs {n}")
        try:
            arrays[k] = np.asarray(arr[:n])
        except Exception as exc:  # noqa: BLE001 - a damaged chunk raises whatever its codec raises
            raise ValueError(f"dataset {path}: 'data/{k}' cannot be read ({type(exc).__name__}: {exc}): the store is "
                             f"damaged, run fbi-data verify {path}") from None
        _check_finite(path, k, arrays[k], ends)
    return ReplayStore(path, arrays, ends, attrs)


def _refuse_damaged(path: str, attrs: dict) -> None:
    """ValueError for a store of this toolkit that the cheap checks of ``fbi-data verify`` fail (a chunk
    missing on disk reads as zeros; lengths that disagree): a model would train on it silently."""
    if "format" not in attrs:  # DP3's and diffusion_policy's stores: nothing of ours to check
        return
    try:
        problems = DatasetReader(path).cheap_problems()
    except DatasetError as exc:
        problems = [str(exc).removeprefix(f"{path}: ")]
    if problems:
        raise ValueError(f"dataset {path} is damaged ({problems[0]}): run fbi-data verify {path}")


def _check_finite(path: str, key: str, values: np.ndarray, ends: np.ndarray) -> None:
    """ValueError naming the array, frame and episode of the first NaN or infinity: a model trained on
    one learns nothing and says nothing."""
    if values.dtype.kind != "f":
        return
    bad = ~np.isfinite(values.reshape(len(values), -1)).all(axis=1)
    if bad.any():
        frame = int(np.argmax(bad))
        episode = int(np.searchsorted(ends, frame, side="right"))
        start = int(ends[episode - 1]) if episode else 0
        raise ValueError(f"dataset {path}: 'data/{key}' is not finite at frame {frame} (episode {episode}, its frame "
                         f"{frame - start}; {int(bad.sum())} frames in all): run fbi-data verify {path}")


def split_episodes(n_episodes: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Episode-wise split: (train ids, val ids), disjoint, sorted; at least one of each."""
    if n_episodes < 2:
        raise ValueError(f"need at least 2 episodes for a train/validation split, got {n_episodes}")
    perm = np.random.default_rng(seed).permutation(n_episodes)
    n_val = min(max(1, int(round(val_fraction * n_episodes))), n_episodes - 1)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


class WindowDataset(torch.utils.data.Dataset):
    """Two-frame windows of the given episodes (see the module docstring for keys)."""

    def __init__(self, store: ReplayStore, episodes: np.ndarray, horizon: int):
        self.store = store
        self.horizon = horizon
        self.episodes = np.asarray(episodes, np.int64)
        frames, ends = [], []
        for e in self.episodes:
            start, end = store.episode_range(int(e))
            frames.append(np.arange(start + 1, end))
            ends.append(np.full(end - start - 1, end))
        self.frames = np.concatenate(frames) if frames else np.zeros(0, np.int64)
        self.ends = np.concatenate(ends) if ends else np.zeros(0, np.int64)
        if len(self.frames) == 0:
            raise ValueError(f"dataset {store.path}: the selected episodes hold no two-frame window")
        #: per-window arrays (len(self), ...) that ``cache_with``'s function computes, by key
        self.cached: dict[str, np.ndarray] = {}
        self._cache_fn: Callable[[dict[str, torch.Tensor]], dict[str, np.ndarray]] | None = None
        self._is_cached = np.zeros(len(self.frames), bool)

    def cache_with(self, fn: Callable[[dict[str, torch.Tensor]], dict[str, np.ndarray]]) -> None:
        """Keep what ``fn(raw batch) -> {key: (B, ...) array}`` computes from the windows' data alone
        (nearest-neighbour indices, the object's rigid fit to the goal): computed for a window in the first
        batch that holds it, then served by ``batch`` under its key in the dtype ``fn`` gave (int16 indices
        are a quarter of the bytes of int64 to copy to a GPU), so a run never computes it twice and never
        before it needs it."""
        self._cache_fn = fn
        self.cached.clear()
        self._is_cached[:] = False

    def fill_cache(self, chunk: int = 2048) -> None:
        """Compute ``cache_with``'s arrays for every window now, ``chunk`` windows a call: where the function
        runs faster on large batches (a GPU) than on a training batch's few new windows."""
        for start in range(0, len(self), chunk):
            self.batch(np.arange(start, min(start + chunk, len(self))))

    def _fill_cache(self, idx: np.ndarray, raw: dict[str, torch.Tensor]) -> None:
        windows, first = np.unique(idx, return_index=True)
        todo = ~self._is_cached[windows]
        if not todo.any():
            return
        rows = torch.from_numpy(first[todo])
        for key, arr in self._cache_fn({k: v[rows] for k, v in raw.items()}).items():
            if key not in self.cached:
                self.cached[key] = np.zeros((len(self), *arr.shape[1:]), arr.dtype)
            self.cached[key][windows[todo]] = arr
        self._is_cached[windows[todo]] = True

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {k: v[0] for k, v in self.batch(np.array([i])).items()}

    def batch(self, idx: np.ndarray) -> dict[str, torch.Tensor]:
        """Vectorised windows for dataset indices ``idx (B,)``: dict of (B, ...) float tensors."""
        t = self.frames[idx]
        a = self.store.arrays
        out: dict[str, torch.Tensor] = {"frame": torch.from_numpy(t.copy())}
        pair = np.stack([t - 1, t], axis=1)  # (B, 2)
        for k, arr in a.items():
            wk = _WINDOW_KEY[k]
            if k in PAIR_KEYS:
                v = arr[pair]
            elif k == "point_flow":
                v = arr[t - 1]
            elif k == "action":
                steps = (t - 1)[:, None] + np.arange(self.horizon)[None]
                v = arr[np.minimum(steps, (self.ends - 1)[idx][:, None])]
            else:
                v = arr[t]
            out[wk] = torch.from_numpy(np.ascontiguousarray(v, np.float32))
        if self._cache_fn is not None:
            self._fill_cache(idx, out)
            for key, arr in self.cached.items():
                out[key] = torch.from_numpy(arr[idx])
        return out


def fit_normalizer(ds: WindowDataset) -> MinMaxNormalizer:
    """Min/max statistics of the training episodes' frames for every loaded continuous key."""
    norm = MinMaxNormalizer()
    a = ds.store.arrays
    frames = np.concatenate([np.arange(*ds.store.episode_range(int(e))) for e in ds.episodes])
    for k in ("state", "action", "point_flow"):
        if k in a:
            norm.fit(k, a[k][frames])
    if "tactile_force" in a:  # one scalar range over all keypoints (N)
        norm.fit("tactile_force", a["tactile_force"][frames].reshape(-1, 1))
    if "point_cloud" in a:
        clouds = [a["point_cloud"][frames].reshape(-1, 3)]
        if "goal_point_cloud" in a:  # all-zero goals mean "no goal": keep them out of the range
            goals = a["goal_point_cloud"][frames]
            clouds.append(goals[np.abs(goals).reshape(len(goals), -1).max(1) > 0].reshape(-1, 3))
        norm.fit("point_cloud", np.concatenate(clouds))
    return norm
