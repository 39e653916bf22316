"""PPO for the toolkit's environments, in one file to read top to bottom (CleanRL style).

    python pipelines/ppo_train.py --env inhand-reorient --total-steps 2000000 --run-dir runs/reorient
    python pipelines/ppo_train.py --resume runs/reorient          # continue a run
    python pipelines/ppo_train.py --env inhand-reorient --init-from runs/reorient --run-dir runs/stage2  # warm start
    python pipelines/ppo_train.py --env inhand-push --backend warp --device cuda --num-envs 4096 \
        --num-steps 16 --minibatch-size 16384 --run-dir runs/push_gpu   # MuJoCo Warp worlds on a GPU

A run directory holds ``config.json`` (these arguments + the env options),
``agent.pt`` (state_dict of :class:`Agent`, observation statistics included),
``train_state.pt`` (optimiser, step counters: for ``--resume``), ``progress.csv``
and TensorBoard events. Clipped-surrogate PPO with GAE, running observation
normalisation, return-based reward scaling, bootstrapping on time-limit truncation.
The loop runs on torch tensors on ``--device``: ``--backend cpu`` steps Gymnasium envs
(CPU MuJoCo) behind :class:`GymTensorEnv`, ``--backend warp`` all worlds at once in
:class:`~fbi_data.envs.inhand_warp.InHandWarpEnv` (MuJoCo Warp, same model).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Literal

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
from torch.distributions import Normal
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from fbi_data.config import add_config_arguments, config_from_arguments, load_config  # noqa: E402
from fbi_data.envs import make_env  # noqa: E402
from fbi_learn.checkpoint import load_state, load_weights  # noqa: E402


@dataclass
class Args:
    """PPO settings (defaults in one place; every field is a ``--kebab-case`` flag)."""

    env: str = "inhand-reorient"
    """Environment name in fbi_data.envs."""
    env_options: dict = field(default_factory=dict)
    """Options of the env config, e.g. {"object": "cube"} (JSON on the command line)."""
    run_dir: str = "runs/ppo"
    """Run directory: config, checkpoints, progress.csv, TensorBoard events."""
    seed: int = 0
    """Seed of the envs, the agent's initialisation and the sampling."""
    total_steps: int = 1_000_000
    """Environment steps (all envs together)."""
    num_envs: int = 16
    """Environments stepped together."""
    backend: Literal["cpu", "warp"] = "cpu"
    """cpu: Gymnasium envs on CPU MuJoCo (see --vector); warp: one batched MuJoCo Warp env on --device."""
    vector: Literal["sync", "async"] = "sync"
    """Backend cpu: sync = all envs in this process; async = one process per env."""
    device: str = "cpu"
    """Torch device of the agent and rollout buffers (and of the physics with --backend warp)."""
    warp_bank_size: int = 1024
    """Backend warp: settled start states made at construction (resets draw from them)."""
    num_steps: int = 128
    """Steps per env per rollout."""
    lr: float = 3e-4
    """Adam learning rate."""
    anneal_lr: bool = True
    """Anneal the learning rate linearly to 0 over the run (--no-anneal-lr: constant)."""
    gamma: float = 0.99
    """Discount factor."""
    gae_lambda: float = 0.95
    """Lambda of generalised advantage estimation."""
    minibatch_size: int = 512
    """Transitions per gradient step."""
    update_epochs: int = 5
    """Passes over each rollout."""
    clip_coef: float = 0.2
    """Clip range of the probability ratio (and of the value update)."""
    ent_coef: float = 0.0
    """Weight of the entropy bonus."""
    vf_coef: float = 0.5
    """Weight of the value loss."""
    max_grad_norm: float = 0.5
    """Gradient norm clip."""
    target_kl: float = 0.05
    """Stop a rollout's update epochs early when the approximate KL exceeds this."""
    hidden: int = 256
    """Width of the actor's and critic's hidden layers."""
    init_log_std: float = -0.5
    """Initial log standard deviation of the Gaussian policy."""
    init_from: str = ""
    """Warm start: a PPO checkpoint directory whose agent (weights, observation statistics, action std) this
    run starts from, with a fresh optimiser (e.g. a curriculum stage)."""
    save_every: int = 20
    """Iterations between checkpoints."""
    threads: int = 1
    """Torch threads (the envs use the rest of the CPU)."""
    progress: bool = True
    """A progress bar (--no-progress: none)."""

    def __post_init__(self):
        for name in ("total_steps", "num_envs", "num_steps", "minibatch_size", "update_epochs", "hidden"):
            if getattr(self, name) < 1:
                raise ValueError(f"Args.{name} must be >= 1, got {getattr(self, name)}")
        if self.vector not in ("sync", "async"):
            raise ValueError(f"Args.vector must be 'sync' or 'async', got {self.vector!r}")
        if self.backend not in ("cpu", "warp"):
            raise ValueError(f"Args.backend must be 'cpu' or 'warp', got {self.backend!r}")

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.num_steps


class SetupError(ValueError):
    """A run that cannot start (missing train state, an incompatible warm start)."""


class RunningMeanStd(nn.Module):
    """Running mean/variance (Chan et al. parallel update), kept as buffers so it
    travels with the state_dict."""

    def __init__(self, shape: tuple[int, ...], eps: float = 1e-4):
        super().__init__()
        self.register_buffer("mean", torch.zeros(shape, dtype=torch.float64))
        self.register_buffer("var", torch.ones(shape, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(eps, dtype=torch.float64))

    def update(self, x: torch.Tensor) -> None:
        x = x.double().reshape(-1, *self.mean.shape)
        b_mean, b_var, n = x.mean(0), x.var(0, unbiased=False), x.shape[0]
        delta, tot = b_mean - self.mean, self.count + n
        self.mean += delta * n / tot
        self.var.copy_((self.var * self.count + b_var * n + delta**2 * self.count * n / tot) / tot)
        self.count.copy_(tot)


def layer(i: int, o: int, std: float = np.sqrt(2)) -> nn.Linear:
    lin = nn.Linear(i, o)
    nn.init.orthogonal_(lin.weight, std)
    nn.init.zeros_(lin.bias)
    return lin


class Agent(nn.Module):
    """Gaussian actor and value critic on normalised observations.

    ``act(obs (B, O)) -> actions (B, A)`` in [-1, 1] is the policy used by collection and
    evaluation: the mean, or a seeded sample of the Gaussian.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256, init_log_std: float = -0.5):
        super().__init__()
        self.obs_rms = RunningMeanStd((obs_dim,))
        self.critic = nn.Sequential(layer(obs_dim, hidden), nn.Tanh(), layer(hidden, hidden), nn.Tanh(), layer(hidden, 1, 1.0))
        self.actor = nn.Sequential(layer(obs_dim, hidden), nn.Tanh(), layer(hidden, hidden), nn.Tanh(), layer(hidden, act_dim, 0.01))
        self.log_std = nn.Parameter(torch.full((act_dim,), init_log_std))

    def normalize(self, obs: torch.Tensor) -> torch.Tensor:
        z = (obs.double() - self.obs_rms.mean) / torch.sqrt(self.obs_rms.var + 1e-8)
        return z.clamp(-10, 10).float()

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(self.normalize(obs)).squeeze(-1)

    def dist(self, obs: torch.Tensor) -> Normal:
        return Normal(self.actor(self.normalize(obs)), self.log_std.exp())

    @torch.no_grad()
    def act(self, obs: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """Mean action, or with ``rng`` a sample of the Gaussian (as in training), clipped to [-1, 1]."""
        mean = self.actor(self.normalize(torch.as_tensor(obs, dtype=torch.float32))).numpy()
        if rng is not None:
            mean = mean + self.log_std.exp().numpy() * rng.standard_normal(mean.shape)
        return np.clip(mean, -1, 1)


def save_agent(run_dir: Path, agent: Agent, args: Args, obs_dim: int, act_dim: int) -> None:
    """``agent.pt`` (state_dict) + ``config.json`` (everything needed to rebuild it)."""
    torch.save(agent.state_dict(), run_dir / "agent.pt")
    cfg = {"args": asdict(args), "obs_dim": obs_dim, "act_dim": act_dim}
    (run_dir / "config.json").write_text(json.dumps(cfg, indent=2))


def load_agent(path: str | Path) -> tuple[Agent, dict]:
    """An :class:`Agent` and its config from a run directory or a checkpoint directory."""
    path = Path(path)
    cfg_file, weights = path / "config.json", path / "agent.pt"
    for f in (cfg_file, weights):
        if not f.exists():
            raise FileNotFoundError(f"{path}: not a PPO checkpoint (missing {f.name})")
    cfg = json.loads(cfg_file.read_text())
    agent = Agent(cfg["obs_dim"], cfg["act_dim"], cfg["args"]["hidden"], cfg["args"]["init_log_std"])
    load_state(agent, load_weights(weights), weights)
    agent.eval()
    return agent, cfg


class GymTensorEnv:
    """A Gymnasium vector env behind the batched env's tensor interface (that of
    :class:`~fbi_data.envs.inhand_warp.InHandWarpEnv`): ``step(action (N, A)) -> obs (N, O),
    reward (N,), terminated (N,), truncated (N,), info`` on ``device``, where ``info`` holds the
    pre-autoreset ``final_obs (N, O)``, ``is_success (N,)`` and ``dropped (N,)``."""

    def __init__(self, envs: gym.vector.VectorEnv, device: torch.device):
        self.envs, self.device = envs, device
        self.num_envs = envs.num_envs
        self.obs_dim, self.act_dim = envs.single_observation_space.shape[0], envs.single_action_space.shape[0]

    def _tensor(self, x: np.ndarray, dtype=torch.float32) -> torch.Tensor:
        return torch.as_tensor(x, dtype=dtype, device=self.device)

    def reset(self, seed: int) -> tuple[torch.Tensor, dict]:
        """All envs reset with seeds ``seed + i``; ``(obs (N, O), info)``."""
        obs, info = self.envs.reset(seed=seed)
        return self._tensor(obs), info

    def step(self, action: torch.Tensor):
        """One step of every env (see the class docstring)."""
        obs, reward, term, trunc, infos = self.envs.step(action.cpu().numpy())
        done = term | trunc
        final, success, dropped = obs.copy(), np.zeros(self.num_envs, bool), np.zeros(self.num_envs, bool)
        for i in np.flatnonzero(done):
            final[i] = infos["final_obs"][i]
            success[i], dropped[i] = infos["final_info"]["is_success"][i], infos["final_info"]["dropped"][i]
        info = {"final_obs": self._tensor(final), "is_success": self._tensor(success, torch.bool),
                "dropped": self._tensor(dropped, torch.bool)}
        return (self._tensor(obs), self._tensor(reward, torch.float64), self._tensor(term, torch.bool),
                self._tensor(trunc, torch.bool), info)

    def close(self) -> None:
        self.envs.close()


def make_vector_env(args: Args):
    """``args.num_envs`` envs of ``args.env`` behind one tensor interface (see :class:`GymTensorEnv`)."""
    if args.backend == "warp":
        from fbi_data.envs.inhand_warp import WarpConfig, make_warp_env

        warp = WarpConfig(num_envs=args.num_envs, device=args.device, seed=args.seed, bank_size=args.warp_bank_size)
        return make_warp_env(args.env, warp, **args.env_options)
    fns = [lambda: make_env(args.env, **args.env_options) for _ in range(args.num_envs)]
    cls = gym.vector.SyncVectorEnv if args.vector == "sync" else gym.vector.AsyncVectorEnv
    # SAME_STEP autoreset: the step that ends an episode returns the reset obs, the
    # final obs in infos["final_obs"] (needed to bootstrap truncated episodes)
    return GymTensorEnv(cls(fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP), torch.device(args.device))


def train(args: Args, resume: bool = False) -> dict:
    """Run PPO; returns the last logged statistics."""
    run_dir = Path(args.run_dir)
    if resume and not (run_dir / "train_state.pt").exists():
        raise SetupError(f"--resume {run_dir}: no train_state.pt there (a shipped checkpoint keeps only "
                                f"the agent: start a new run with --init-from {run_dir})")
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)  # noqa: NPY002 - gymnasium's samplers draw from numpy's global generator
    device = torch.device(args.device)
    envs = make_vector_env(args)
    obs_dim, act_dim = envs.obs_dim, envs.act_dim
    agent = Agent(obs_dim, act_dim, args.hidden, args.init_log_std).to(device)
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.lr, eps=1e-5)
    ret_rms = RunningMeanStd(()).to(device)  # reward scaling by the std of discounted returns
    state = {"global_step": 0, "iteration": 0, "wall_s": 0.0}
    if resume:
        try:
            agent_file, state_file = run_dir / "agent.pt", run_dir / "train_state.pt"
            load_state(agent, load_weights(agent_file, map_location=device), agent_file)
            ts = load_weights(state_file, ("optimizer", "ret_rms", "state"), map_location=device)
            load_state(optimizer, ts["optimizer"], state_file, "optimiser state")
            load_state(ret_rms, ts["ret_rms"], state_file, "return statistics")
        except ValueError as exc:
            raise SetupError(f"--resume: {exc}") from None
        state = ts["state"]
    elif args.init_from:
        init, init_cfg = load_agent(args.init_from)
        if (init_cfg["obs_dim"], init_cfg["act_dim"]) != (obs_dim, act_dim):
            raise SetupError(f"--init-from {args.init_from}: agent of {init_cfg['obs_dim']} observations and "
                             f"{init_cfg['act_dim']} actions, env {args.env} has {obs_dim} and {act_dim}")
        if init_cfg["args"]["hidden"] != args.hidden:
            raise SetupError(f"--init-from {args.init_from}: hidden {init_cfg['args']['hidden']}, this run {args.hidden}")
        agent.load_state_dict(init.state_dict())

    from torch.utils.tensorboard import SummaryWriter

    tb = SummaryWriter(str(run_dir))
    csv_path = run_dir / "progress.csv"
    csv_file = csv_path.open("a", newline="")
    columns = ["iteration", "global_step", "wall_s", "sps", "episodes", "success", "return", "dropped",
               "pg_loss", "v_loss", "entropy", "approx_kl", "clipfrac"]
    writer = csv.DictWriter(csv_file, fieldnames=columns)
    if csv_path.stat().st_size == 0:
        writer.writeheader()

    # rollout storage, (num_steps, num_envs, ...)
    S, N = args.num_steps, args.num_envs
    obs_buf = torch.zeros((S, N, obs_dim), device=device)
    act_buf = torch.zeros((S, N, act_dim), device=device)
    logp_buf, rew_buf, done_buf, val_buf = (torch.zeros((S, N), device=device) for _ in range(4))

    next_obs, _ = envs.reset(seed=args.seed + 1000 * state["iteration"])
    disc_ret, ep_ret = torch.zeros(N, dtype=torch.float64, device=device), torch.zeros(N, dtype=torch.float64, device=device)
    num_iters = max(1, args.total_steps // args.batch_size)
    bar = tqdm(total=num_iters * args.batch_size, initial=state["global_step"], unit="step", desc=args.env,
               disable=not args.progress, dynamic_ncols=True)
    last = {}
    while state["iteration"] < num_iters:
        t0 = time.time()
        if args.anneal_lr:
            optimizer.param_groups[0]["lr"] = args.lr * (1.0 - state["iteration"] / num_iters)
        agent.obs_rms.update(next_obs)
        ep_stats = []

        # 1. collect a rollout with the current policy
        for step in range(S):
            obs_buf[step] = next_obs
            with torch.no_grad():
                dist = agent.dist(next_obs)
                action = dist.sample()
                logp_buf[step] = dist.log_prob(action).sum(-1)
                val_buf[step] = agent.value(next_obs)
            act_buf[step] = action
            obs, reward, term, trunc, info = envs.step(action.clamp(-1, 1))
            reward = reward.double()
            ep_ret += reward
            # bootstrap time-limit truncation with the value of the final observation
            boot = trunc & ~term
            if boot.any():
                with torch.no_grad():
                    fv = agent.value(info["final_obs"]).double() * torch.sqrt(ret_rms.var + 1e-8)
                reward = torch.where(boot, reward + args.gamma * fv, reward)
            done = term | trunc
            disc_ret = disc_ret * args.gamma + reward
            ret_rms.update(disc_ret)
            disc_ret[done] = 0.0
            rew_buf[step] = (reward / torch.sqrt(ret_rms.var + 1e-8)).float()
            done_buf[step] = done.float()
            if done.any():
                ep_stats.append(torch.stack([info["is_success"][done].double(), ep_ret[done], info["dropped"][done].double()], 1))
                ep_ret[done] = 0.0
            next_obs = obs
            agent.obs_rms.update(next_obs)
        state["global_step"] += args.batch_size

        # 2. generalised advantage estimation
        with torch.no_grad():
            next_value = agent.value(next_obs)
            adv = torch.zeros((S, N), device=device)
            last_gae = torch.zeros(N, device=device)
            for t in reversed(range(S)):
                nonterminal = 1.0 - done_buf[t]
                nv = next_value if t == S - 1 else val_buf[t + 1]
                delta = rew_buf[t] + args.gamma * nv * nonterminal - val_buf[t]
                last_gae = delta + args.gamma * args.gae_lambda * nonterminal * last_gae
                adv[t] = last_gae
            returns = adv + val_buf

        # 3. clipped-surrogate updates on shuffled minibatches
        b_obs, b_act = obs_buf.reshape(-1, obs_dim), act_buf.reshape(-1, act_dim)
        b_logp, b_adv, b_ret, b_val = logp_buf.reshape(-1), adv.reshape(-1), returns.reshape(-1), val_buf.reshape(-1)
        clipfracs, approx_kl = [], torch.tensor(0.0)
        for _ in range(args.update_epochs):
            perm = torch.randperm(args.batch_size, device=device)
            for start in range(0, args.batch_size, args.minibatch_size):
                mb = perm[start : start + args.minibatch_size]
                dist = agent.dist(b_obs[mb])
                logp = dist.log_prob(b_act[mb]).sum(-1)
                ratio = (logp - b_logp[mb]).exp()
                with torch.no_grad():
                    approx_kl = ((ratio - 1) - (logp - b_logp[mb])).mean()
                    clipfracs.append(((ratio - 1.0).abs() > args.clip_coef).float().mean().item())
                a = b_adv[mb]
                a = (a - a.mean()) / (a.std() + 1e-8)
                pg_loss = torch.max(-a * ratio, -a * ratio.clamp(1 - args.clip_coef, 1 + args.clip_coef)).mean()
                v = agent.value(b_obs[mb])
                v_clipped = b_val[mb] + (v - b_val[mb]).clamp(-args.clip_coef, args.clip_coef)
                v_loss = 0.5 * torch.max((v - b_ret[mb]) ** 2, (v_clipped - b_ret[mb]) ** 2).mean()
                entropy = dist.entropy().sum(-1).mean()
                loss = pg_loss - args.ent_coef * entropy + args.vf_coef * v_loss
                optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                optimizer.step()
            if approx_kl > args.target_kl:
                break

        # 4. log and checkpoint
        state["iteration"] += 1
        dt = time.time() - t0
        state["wall_s"] += dt
        ep = torch.cat(ep_stats).cpu().numpy() if ep_stats else np.full((0, 3), np.nan)
        last = {
            "iteration": state["iteration"], "global_step": state["global_step"], "wall_s": round(state["wall_s"], 1),
            "sps": round(args.batch_size / dt, 1), "episodes": len(ep),
            "success": float(np.mean(ep[:, 0])) if len(ep) else np.nan,
            "return": float(np.mean(ep[:, 1])) if len(ep) else np.nan,
            "dropped": float(np.mean(ep[:, 2])) if len(ep) else np.nan,
            "pg_loss": pg_loss.item(), "v_loss": v_loss.item(), "entropy": entropy.item(),
            "approx_kl": approx_kl.item(), "clipfrac": float(np.mean(clipfracs)),
        }
        for k, v in last.items():
            if k not in ("iteration", "global_step") and np.isfinite(v):
                tb.add_scalar(f"train/{k}", v, state["global_step"])
        writer.writerow(last)
        csv_file.flush()
        bar.update(args.batch_size)
        bar.set_postfix(success=f"{last['success']:.2f}", drop=f"{last['dropped']:.2f}", sps=f"{last['sps']:.0f}")
        if state["iteration"] % args.save_every == 0 or state["iteration"] == num_iters:
            save_agent(run_dir, agent, args, obs_dim, act_dim)
            torch.save({"optimizer": optimizer.state_dict(), "ret_rms": ret_rms.state_dict(), "state": state},
                       run_dir / "train_state.pt")
    bar.close()
    csv_file.close()
    tb.close()
    envs.close()
    return last


def parse_args(argv: list[str] | None = None) -> tuple[Args, bool]:
    """Flags from the fields of :class:`Args`; ``--resume RUN_DIR`` reloads that run's config (strictly)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--resume", metavar="RUN_DIR", help="continue the run in RUN_DIR (its config.json wins)")
    names = [f.name for f in fields(Args)]
    add_config_arguments(p, Args, names, types_={"env_options": json.loads})
    ns = p.parse_args(argv)
    base = None
    if ns.resume:
        cfg_file = Path(ns.resume) / "config.json"
        if not cfg_file.exists():
            p.exit(2, f"ppo_train: error: --resume {ns.resume}: no config.json there\n")
        try:
            base = load_config(Args, {**json.loads(cfg_file.read_text())["args"], "run_dir": ns.resume}, str(cfg_file))
        except ValueError as exc:
            p.exit(2, f"ppo_train: error: {exc}\n")
        names = ["total_steps"]  # allow extending a run; every other setting is the run's own
    try:
        return config_from_arguments(Args, ns, names, base=base), base is not None
    except ValueError as exc:
        p.exit(2, f"ppo_train: error: {exc}\n")


if __name__ == "__main__":
    a, resume = parse_args()
    try:
        print(json.dumps(train(a, resume=resume)))
    except (ValueError, FileNotFoundError) as exc:  # SetupError; a checkpoint that cannot be read; "not a PPO checkpoint"
        sys.exit(f"ppo_train: error: {exc}")
