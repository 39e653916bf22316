"""A state-MLP behaviour-cloning baseline: the reference row that says whether demos can be imitated.

It sees privileged state, not clouds: the hand joints at t-1 and t and the object and goal poses,
and predicts the next ``n_action_steps`` actions from the demonstrations of an ``fbi-rl`` file. A
cloud policy that trails it on the same demos under the same execution is losing information in its
encoders, not in the data (docs/results.md). Trained in seconds on a CPU.

    run = fit_state_bc("rl.h5", "runs/state_bc", StateBCConfig())
    policy = StateBCPolicy(run)                      # a ChunkPolicy
    observer = StateObserver(policy.config)          # and its obs_fn
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch import nn

from fbi_data.envs.closed_loop import TwoFrameHistory
from fbi_data.trajectory import TrajectoryReader
from fbi_data.transforms import quat_conj, quat_mul

from .checkpoint import load_state, load_weights
from .layers import mlp

#: ``kind`` in a state-BC run's config.json: what tells it from an ``fbi-learn fit`` run
RUN_KIND = "fbi-state-bc"
#: values of ``StateBCConfig.object_features``
OBJECT_FEATURES = ("pose", "relative", "none")


def is_state_bc_run(run: str | Path) -> bool:
    """Whether the folder ``run`` holds a state-BC run (:func:`fit_state_bc`'s config.json)."""
    try:
        return json.loads((Path(run) / "config.json").read_text()).get("kind") == RUN_KIND
    except (OSError, ValueError, AttributeError):
        return False


@dataclass
class StateBCConfig:
    """Settings of :func:`fit_state_bc` (defaults in one place)."""

    n_action_steps: int = 8
    """Actions predicted (and executed) per call: a_t .. a_{t+n-1}."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of the MLP."""
    steps: int = 3000
    """Adam steps."""
    batch_size: int = 256
    """Frames per Adam step."""
    lr: float = 1e-3
    """Adam's learning rate (cosine-annealed to 0 over ``steps``)."""
    seed: int = 0
    """Seed of the initialisation and the batches."""
    object_features: str = "pose"
    """What the baseline sees of the object and the goal: ``pose`` (the goal-minus-object position, the
    object's quaternion and the goal's rotation relative to it), ``relative`` (the position and the relative
    rotation only: what a rigid fit of the object's visible points onto the goal cloud estimates,
    :class:`fbi_learn.closed_loop.CloudStateObserver`) or ``none`` (zeroed: only the joints, the level of a
    policy that ignores where the object is)."""
    position_noise: float = 0.0
    """Standard deviation (m) of Gaussian noise on the goal-minus-object position, drawn anew for every training
    sample and, through :class:`StateObserver`, every closed-loop observation: the precision of the object
    estimate a cloud policy could have (``table_diagnostics.py precision``; 0: exact)."""

    def __post_init__(self) -> None:
        for name in ("n_action_steps", "steps", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"StateBCConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.object_features not in OBJECT_FEATURES:
            raise ValueError(f"StateBCConfig.object_features must be one of {OBJECT_FEATURES}, got {self.object_features!r}")
        if self.position_noise < 0:
            raise ValueError(f"StateBCConfig.position_noise must be >= 0 (m), got {self.position_noise}")
        self.hidden = tuple(self.hidden)


def _canonical(q: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) wxyz with w >= 0 (q and -q are one rotation)."""
    return np.where(q[..., :1] < 0, -q, q)


def state_features(qpos_prev: np.ndarray, qpos: np.ndarray, object_pose: np.ndarray, goal_pose: np.ndarray) -> np.ndarray:
    """(..., 2J + 11) float32: joints (rad) at t, their change since t-1, goal minus object position (cm),
    the object's quaternion and the goal relative to it (wxyz, w >= 0)."""
    rel = _canonical(quat_mul(goal_pose[..., 3:7], quat_conj(object_pose[..., 3:7])))
    parts = [qpos, qpos - qpos_prev, 100.0 * (goal_pose[..., :3] - object_pose[..., :3]),
             _canonical(object_pose[..., 3:7]), rel]
    return np.concatenate(parts, axis=-1).astype(np.float32)


def position_columns(n_features: int) -> slice:
    """The goal-minus-object position (cm) in :func:`state_features`' ``n_features`` = 2J + 11 columns."""
    j2 = n_features - 11
    return slice(j2, j2 + 3)


def degrade(x: np.ndarray, cfg: StateBCConfig, rng: np.random.Generator) -> np.ndarray:
    """Features ``x (..., F)`` as ``cfg`` lets the baseline see them: ``object_features`` zeroes what it
    hides, ``position_noise`` blurs the position."""
    if cfg.object_features == "pose" and cfg.position_noise == 0:
        return x
    x = x.copy()
    cols = position_columns(x.shape[-1])
    if cfg.object_features == "none":
        x[..., cols.start:] = 0.0
    elif cfg.object_features == "relative":
        x[..., cols.stop:cols.stop + 4] = 0.0  # the object's own quaternion
    if cfg.position_noise and cfg.object_features != "none":
        x[..., cols] += rng.normal(0.0, 100.0 * cfg.position_noise, x[..., cols].shape).astype(x.dtype)
    return x


def demo_windows(rl_path: str | Path, n_action_steps: int, episodes: list[str] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Features (N, F) and action targets (N, n, A) of every frame of the file's episodes (or of the
    named ones); targets past an episode's end repeat its last action."""
    xs, ys = [], []
    with TrajectoryReader(rl_path) as r:
        for name in episodes if episodes is not None else r.episode_names:
            ep = r.load_episode(name)
            if ep.actions is None or ep.goal_pose is None:
                raise ValueError(f"{rl_path}: episode {name}: state BC needs fields 'actions' and 'goal_pose'")
            T = len(ep.hand_qpos)
            prev = ep.hand_qpos[np.maximum(np.arange(T) - 1, 0)]
            goal = np.broadcast_to(ep.goal_pose, (T, 7))
            xs.append(state_features(prev, ep.hand_qpos, ep.object_pose, goal))
            steps = np.minimum(np.arange(T)[:, None] + np.arange(n_action_steps)[None], T - 1)
            ys.append(ep.actions[steps].astype(np.float32))
    return np.concatenate(xs), np.concatenate(ys)


class StateMLP(nn.Module):
    """Standardised features -> n_action_steps actions in [-1, 1] (tanh)."""

    def __init__(self, n_features: int, action_dim: int, cfg: StateBCConfig, mean: np.ndarray, std: np.ndarray):
        super().__init__()
        self.n, self.a = cfg.n_action_steps, action_dim
        self.net = mlp([n_features, *cfg.hidden, cfg.n_action_steps * action_dim])
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32))
        self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net((x - self.mean) / self.std)).view(-1, self.n, self.a)


def fit_state_bc(rl_paths: str | Path | list, out: str | Path, cfg: StateBCConfig, episodes: list[str] | None = None
                 ) -> Path:
    """Train the baseline on the episodes of one ``fbi-rl`` file or a list of them, write ``out/``
    (``model.pt`` state_dict, ``config.json``) and return ``out``. ``episodes``: the names to use of the
    first file (the demos' training split a policy shares), every episode of the others (corrective rounds)."""
    files = [rl_paths] if isinstance(rl_paths, str | Path) else list(rl_paths)
    parts = [demo_windows(f, cfg.n_action_steps, episodes if i == 0 else None) for i, f in enumerate(files)]
    x, y = np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
    gen = torch.Generator().manual_seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    x = degrade(x, replace(cfg, position_noise=0.0), np.random.default_rng(cfg.seed))
    mean, std = x.mean(0), x.std(0) + 1e-3
    model = StateMLP(x.shape[1], y.shape[2], cfg, mean, std)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.steps)
    xt, yt = torch.from_numpy(x), torch.from_numpy(y)
    cols = position_columns(x.shape[1])
    noise_cm = 100.0 * cfg.position_noise if cfg.object_features != "none" else 0.0
    for _ in range(cfg.steps):
        idx = torch.randint(len(xt), (cfg.batch_size,), generator=gen)
        xb = xt[idx]
        if noise_cm:
            xb = xb.clone()
            xb[:, cols] += noise_cm * torch.randn(len(idx), 3, generator=gen)
        loss = (model(xb) - yt[idx]).pow(2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.save(model.state_dict(), out / "model.pt")
    meta = {"kind": RUN_KIND, "config": asdict(cfg), "episodes": episodes, "n_features": int(x.shape[1]), "action_dim": int(y.shape[2]),
            "data": [str(f) for f in files], "frames": int(len(x)), "final_loss": float(loss.detach())}
    (out / "config.json").write_text(json.dumps(meta, indent=1) + "\n")
    return out


class StateObserver(TwoFrameHistory):
    """``obs_fn`` of :class:`StateBCPolicy`: the state features of the env's last two frames, as ``cfg``
    (the run's :class:`StateBCConfig`, :meth:`StateBCPolicy.config`) lets the baseline see them."""

    def __init__(self, cfg: StateBCConfig | None = None, seed: int = 0):
        super().__init__()
        self.cfg, self.seed, self.rng = cfg or StateBCConfig(), seed, np.random.default_rng(seed)

    def reset(self, seed: int = 0) -> None:
        super().reset(seed)
        self.rng = np.random.default_rng([self.seed, seed])  # each episode's noise from its own seed

    def __call__(self, env) -> dict[str, np.ndarray]:
        (q0, _), (q1, pose) = self.frames(env)
        return {"features": degrade(state_features(q0, q1, pose, env.goal_pose), self.cfg, self.rng)}


class StateBCPolicy:
    """A trained baseline as a chunk policy: ``policy(obs) -> (action_steps, A)``, the first ``action_steps``
    (default: all ``n_action_steps``) of the chunk it predicts."""

    def __init__(self, run_dir: str | Path, action_steps: int | None = None):
        run_dir = Path(run_dir)
        meta = json.loads((run_dir / "config.json").read_text())
        if meta.get("kind") != RUN_KIND:
            raise ValueError(f"{run_dir}: not a state-BC run (its config.json has no kind {RUN_KIND!r})")
        self.config = cfg = StateBCConfig(**meta["config"])
        self.action_steps = action_steps or cfg.n_action_steps
        if not 1 <= self.action_steps <= cfg.n_action_steps:
            raise ValueError(f"{run_dir}: the state-BC run predicts {cfg.n_action_steps} actions, fewer than "
                             f"action_steps {self.action_steps}")
        self.model = StateMLP(meta["n_features"], meta["action_dim"], cfg, np.zeros(meta["n_features"]),
                              np.ones(meta["n_features"]))
        load_state(self.model, load_weights(run_dir / "model.pt"), run_dir / "model.pt")
        self.model.eval()

    @torch.no_grad()
    def __call__(self, obs: dict) -> np.ndarray:
        return self.model(torch.from_numpy(obs["features"])[None])[0, : self.action_steps].numpy()
