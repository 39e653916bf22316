"""Why the closed-loop table comes out as it does: the measurements of docs/results.md ("Why").

    python pipelines/table_diagnostics.py demos      --work runs/table   # the demos' actions, numerically
    python pipelines/table_diagnostics.py samples    --work runs/table   # held-out action error of the policies
    python pipelines/table_diagnostics.py execution                      # the demonstrator under the closed loop's execution
    python pipelines/table_diagnostics.py replan     --work runs/table --ema 1.0 --execute-steps 4
    python pipelines/table_diagnostics.py smooth-demos --work runs/smooth   # demos at EMA 0.5, 3 methods (~16 min)
    python pipelines/table_diagnostics.py precision  --work runs/quick --noise-mm 0.5 1 2
    python pipelines/table_diagnostics.py inputs     --work runs/quick   # what tactile adds to an action predictor

``demos``: per task, the held-out demos' action variance (normalised to [-1, 1] as the policy sees
them), the error of always predicting the training mean, of predicting the previous action, and the
share of action values at the bounds. ``samples``: each main policy's held-out action error (128
windows): one sample, the mean of 8 samples and the spread of the samples, by sampling steps.
``execution``: the shipped PPO agents (the demos' generator) and random actions under the raw
execution, EMA 0.5 (the paper's smoothing on hardware), and the agent's own plan of 8 actions
executed open loop (planned on a twin of the env), with and without EMA 0.5.
``replan``: the table's policies in closed loop with another execution (EMA, steps per chunk).
``smooth-demos``: medium's sizes with demos collected through a moving average of the agent's
actions (``demo_action_ema=0.5``), for the methods that need no Flow2Tactile run (resumable stages).
``precision``: how precisely a policy must know where the object is: the state baseline refitted with
the object's position seen through noise of each ``--noise-mm`` (in training and closed loop, and in
closed loop only), without the object, and on the relative pose run on the clouds' rigid-fit estimate;
and how much the clouds' object centroid jitters from frame to frame (``centroid_jitter``).
``inputs``: what each input tells about the demos' actions beyond the joint state and the goal: the held-out
action error of a per-frame MLP fitted on the table's training demos with each of :data:`INPUT_SETS`
(tactile: the store's binary contact at every keypoint; tactile_link: per link), mean ± std over fits.
Every row uses the table's protocol otherwise: seeds 0, 1, 2 x 20 episodes, 0.1 rad / 1 mm.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pipelines.paper_table import METHOD_ROWS, SHORT, TASKS, _checkpoint_options  # noqa: E402


def _actions(work: Path, task: str) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray]]:
    """Normalised actions (frames, A) and the train / held-out episodes' slices of a table's task."""
    import zarr

    tdir = work / SHORT[task]
    root = zarr.open_group(str(tdir / "dataset.zarr"), mode="r")
    run = tdir / "run_fbi"  # the main table's split and normaliser (a data-scale run has fewer demos)
    norm = json.loads((run / "normalizer.json").read_text())["action"]
    lo, hi = np.asarray(norm["min"]), np.asarray(norm["max"])
    z = 2 * (root["data"]["action"][:] - lo) / np.maximum(hi - lo, 1e-12) - 1
    ends = root["meta"]["episode_ends"][:]
    starts = np.r_[0, ends[:-1]]
    meta = json.loads((run / "meta.json").read_text())
    part = lambda eps: [z[starts[e]:ends[e]] for e in eps]  # noqa: E731
    return z, part(meta["train_episodes"]), part(meta["val_episodes"])


def demos(work: Path) -> dict:
    out = {}
    for task in TASKS:
        z, train, val = _actions(work, task)
        zv, mean = np.concatenate(val), np.concatenate(train).mean(0)
        out[task] = {"variance": float(zv.var(0).mean()), "train-mean error": float(((zv - mean) ** 2).mean()),
                     "previous-action error": float(np.mean(np.concatenate([((e[1:] - e[:-1]) ** 2).ravel() for e in val]))),
                     "at the bounds": float((np.abs(np.abs(z) - 1) < 1e-4).mean()),
                     "frames": int(len(z)), "median frames per demo": float(np.median([len(e) for e in train + val]))}
        print(task, {k: round(v, 3) for k, v in out[task].items()}, flush=True)
    return out


def samples(work: Path) -> dict:
    import torch

    from fbi_learn.dataset import required_keys
    from fbi_learn.evaluate import _eval_windows
    from fbi_learn.train import load_run

    out = {}
    for task in TASKS:
        for name in ("fbi-no-tactile", "dp3"):
            model, cfg, meta = load_run(work / SHORT[task] / f"run_{name}", "cpu")
            ds, _ = _eval_windows(meta["data"], meta, required_keys("policy", cfg.policy.tactile), cfg.data.horizon)
            idx = np.sort(np.random.default_rng(0).choice(len(ds), size=min(128, len(ds)), replace=False))
            batch, n = ds.batch(idx), model.normalizer
            gt = n.normalize("action", batch["action"])
            gen = torch.Generator().manual_seed(0)
            row = {}
            for steps in (1, 4, 16) if cfg.gen.objective != "ddim" else (cfg.gen.ddim_inference_steps,):
                pred = torch.stack([n.normalize("action", model.predict_action(batch, gen, steps=steps)["action_pred"])
                                    for _ in range(8)])
                row[f"{steps} steps"] = {"one sample": float((pred[0] - gt).pow(2).mean()),
                                         "mean of 8": float((pred.mean(0) - gt).pow(2).mean()),
                                         "spread": float(pred.var(0).mean())}
            out[f"{task} {name}"] = row
            print(task, name, json.dumps(row), flush=True)
    return out


def execution() -> dict:
    from fbi_data.envs.closed_loop import RandomPolicy, SmoothingConfig, evaluate, privileged_observation
    from pipelines.evaluate import ExpertPlanner, PPOPolicy, simulator_state
    from pipelines.ppo_train import load_agent

    raw, ema = SmoothingConfig(), SmoothingConfig(ema=0.5)
    out = {}
    for task, ckpt in TASKS.items():
        agent = load_agent(ckpt)[0]
        act_dim = agent.log_std.shape[-1]
        opts = _checkpoint_options(task)
        plan = ExpertPlanner(agent, task, 8, opts)
        rows = {"PPO, raw": (PPOPolicy(agent), raw, privileged_observation),
                "PPO, EMA 0.5": (PPOPolicy(agent), ema, privileged_observation),
                "PPO's own 8-step plan": (plan, raw, simulator_state),
                "PPO's own 8-step plan, EMA 0.5": (plan, ema, simulator_state),
                "random, raw": (RandomPolicy(act_dim), raw, privileged_observation)}
        for name, (policy, smoothing, obs_fn) in rows.items():
            r = evaluate(policy, task, 20, (0, 1, 2), obs_fn=obs_fn, smoothing=smoothing, env_options=opts)
            out[f"{task} | {name}"] = {k: r[k] for k in ("success_mean", "success_std", "success_held_mean", "success_held_std")}
            print(task, name, f"first touch {100 * r['success_mean']:.1f} ± {100 * r['success_std']:.1f}, held "
                  f"{100 * r['success_held_mean']:.1f} ± {100 * r['success_held_std']:.1f}", flush=True)
    return out


def replan(work: Path, ema: float, execute_steps: int) -> dict:
    from fbi_data.dataset import open_dataset
    from fbi_data.envs.closed_loop import SmoothingConfig, evaluate
    from fbi_learn.closed_loop import FBIPolicy, ReplayObserver
    from fbi_learn.train import load_run

    smoothing = SmoothingConfig(ema=ema, execute_steps=execute_steps)
    out = {}
    for task in TASKS:
        for label, (run_name, mode) in METHOD_ROWS.items():
            run = work / SHORT[task] / f"run_{run_name}"
            meta = load_run(run, "cpu")[2]
            r = evaluate(FBIPolicy(run, mode, "cpu"), task, episodes=20, seeds=(0, 1, 2),
                         obs_fn=ReplayObserver(dict(open_dataset(meta["data"]).attrs), "cpu"),
                         smoothing=smoothing, env_options=_checkpoint_options(task))
            out[f"{task} | {label}"] = [r["success_mean"], r["success_std"]]
            print(task, label, f"{100 * r['success_mean']:.1f} ± {100 * r['success_std']:.1f}", flush=True)
    return out


def smooth_demos(work: Path) -> dict:
    from fbi_learn.config import make_config
    from pipelines.paper_table import CONFIGS, METHODS, Stages, closed_loop_run, collect_demos, fit_run, replay_demos

    cfg = replace(CONFIGS["medium"], demo_action_ema=0.5)
    st = Stages(work)
    horizon = make_config(cfg.preset, [f"{k}={json.dumps(v)}" for k, v in cfg.learner.items()]).data.horizon
    out = {}
    for task in cfg.tasks:
        tdir = work / SHORT[task]
        tdir.mkdir(parents=True, exist_ok=True)
        rl, store = tdir / "rl.h5", tdir / "dataset.zarr"
        st.run(f"collect {task}", collect_demos, task, rl, cfg, horizon)
        st.run(f"replay {task}", replay_demos, rl, store, cfg.points)
        for name, overrides in METHODS.items():
            st.run(f"fit {name} {task}", fit_run, store, tdir / f"run_{name}", "policy", cfg, overrides)
            r = st.run(f"closed loop {name} {task}", closed_loop_run, tdir / f"run_{name}", task, cfg)["visuotactile"]
            out[f"{task} | {name}"] = [r["success_mean"], r["success_std"]]
            print(task, name, f"{100 * r['success_mean']:.1f} ± {100 * r['success_std']:.1f}", flush=True)
    return out


def centroid_jitter(store: Path) -> dict:
    """How steadily a store's clouds locate the object: the visible object points per frame and the
    frame-to-frame change (mm, rms per palm-plane axis x / y) of their centroid minus the object's true
    position. The object moves in the difference's both terms, so what is left is the clouds' own noise
    (sampling and occlusion), the floor of any object estimate made from one frame."""
    import zarr

    root = zarr.open_group(str(store), mode="r")
    obj = list(root.attrs["segment_names"]).index("object")
    pts, seg, pose = (root["data"][k][:] for k in ("point_cloud", "point_segment", "object_pose"))
    ends = root["meta"]["episode_ends"][:]
    mask = seg == obj
    n = mask.sum(1)
    off = 1000.0 * ((pts * mask[..., None]).sum(1) / np.maximum(n, 1)[:, None] - pose[:, :3])
    steps = np.concatenate([np.diff(off[s:e, :2], axis=0) for s, e in zip(np.r_[0, ends[:-1]], ends) if e - s > 1])
    return {"object_points": float(n.mean()), "jitter_rms_mm": [float(v) for v in np.sqrt((steps ** 2).mean(0))]}


def precision(work: Path, noise_mm: list[float], episodes: int = 20) -> dict:
    """The state-MLP baseline of each task in ``work`` refitted on its training demos with the object's
    position seen through Gaussian noise of each ``noise_mm``, in training and closed loop alike (as a cloud
    policy sees it) and in closed loop only (the exact fit, observed noisily); without the object and goal
    at all; and fitted on the relative pose only, run on the clouds' rigid-fit estimate of it
    (:class:`fbi_learn.closed_loop.CloudStateObserver`). The table's closed-loop protocol. Beside it, the
    clouds' :func:`centroid_jitter` and the estimate's error."""
    from fbi_data.dataset import open_dataset
    from fbi_data.envs.closed_loop import evaluate
    from fbi_learn.closed_loop import CloudStateObserver
    from fbi_learn.state_bc import StateBCConfig, StateBCPolicy, StateObserver, fit_state_bc

    out = {}
    for task in TASKS:
        tdir = work / SHORT[task]
        if not (tdir / "run_state_bc").is_dir():
            continue
        meta = json.loads((tdir / "run_state_bc" / "config.json").read_text())
        base = StateBCConfig(**meta["config"])
        jit = centroid_jitter(tdir / "dataset.zarr")
        out[f"{task} | clouds"] = jit
        print(task, f"clouds: {jit['object_points']:.1f} object points a frame, centroid jitter x / y "
              f"{jit['jitter_rms_mm'][0]:.2f} / {jit['jitter_rms_mm'][1]:.2f} mm rms", flush=True)
        fits = {"exact": base, "joints only (no object, no goal)": replace(base, object_features="none"),
                "relative pose only": replace(base, object_features="relative")}
        fits |= {f"position noise {mm:g} mm": replace(base, position_noise=mm / 1000.0) for mm in noise_mm if mm > 0}
        policies = {}
        for name, cfg in fits.items():
            folder = tdir / "diagnostics" / f"state_bc_{name.split(' (')[0].replace(' ', '_')}"
            policies[name] = StateBCPolicy(fit_state_bc(tdir / "rl.h5", folder, cfg, meta["episodes"]))
        rows = {name: (policy, StateObserver(policy.config, seed=1)) for name, policy in policies.items()}
        rows |= {f"position noise {mm:g} mm, closed loop only":
                 (policies["exact"], StateObserver(replace(base, position_noise=mm / 1000.0), seed=1)) for mm in noise_mm if mm > 0}
        relative = policies["relative pose only"]
        cloud = CloudStateObserver(relative.config, dict(open_dataset(tdir / "dataset.zarr").attrs))
        rows["relative pose only, closed loop on the clouds' rigid-fit estimate"] = (relative, cloud)
        for name, (policy, obs_fn) in rows.items():
            r = evaluate(policy, task, episodes, (0, 1, 2), obs_fn=obs_fn, env_options=_checkpoint_options(task))
            out[f"{task} | {name}"] = {k: r[k] for k in ("success_mean", "success_std", "success_held_mean", "success_held_std")}
            print(task, name, f"first touch {100 * r['success_mean']:.1f} ± {100 * r['success_std']:.1f}, held "
                  f"{100 * r['success_held_mean']:.1f} ± {100 * r['success_held_std']:.1f}", flush=True)
        err = np.asarray(cloud.position_errors_mm)
        jit["estimate_error_mm"] = {"median": float(np.median(err)), "p90": float(np.percentile(err, 90))}
        print(task, f"the rigid-fit estimate's palm-plane error: median {jit['estimate_error_mm']['median']:.2f} mm, "
              f"90th percentile {jit['estimate_error_mm']['p90']:.2f} mm", flush=True)
    return out


#: the per-frame inputs of :func:`inputs` (scaled by :func:`_input_scale`): store arrays under ``data/``, and
#: ``tactile_change``: tactile(t) - tactile(t-1) in the episode (-1, 0, 1; 0 at its first frame)
INPUT_SETS = {"state + goal": ("state", "goal_pose"),
              "state + goal + tactile": ("state", "goal_pose", "tactile"),
              "state + goal + tactile change": ("state", "goal_pose", "tactile_change"),
              "state + goal + tactile_link": ("state", "goal_pose", "tactile_link"),
              "state + goal + sensor": ("state", "goal_pose", "sensor"),
              "state + goal + object pose": ("state", "goal_pose", "object_pose"),
              "state + goal + object pose + tactile": ("state", "goal_pose", "object_pose", "tactile")}


def _frame_input(data, key: str, first: np.ndarray) -> np.ndarray:
    """(frames, width) float64 of one :data:`INPUT_SETS` key; ``first``: (frames,) bool, an episode's first frame."""
    if key == "tactile_change":
        t = np.asarray(data["tactile"][:], np.float64)
        change = np.diff(t, axis=0, prepend=t[:1])
        change[first] = 0.0
        return change
    a = np.asarray(data[key][:], np.float64)
    return a.reshape(len(a), -1)


def _input_scale(key: str, part: np.ndarray, train: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(offset, scale) per column of one :func:`_frame_input` part, from the training frames: the binary
    ``tactile*`` as they are; ``sensor`` by one scale over all its taxels (N), as the policy's force input (most
    taxels read 0 in every training frame); every other column by its own mean and std."""
    width = part.shape[1]
    if key.startswith("tactile"):
        return np.zeros(width), np.ones(width)
    if key == "sensor":
        return np.zeros(width), np.full(width, max(float(part[train].std()), 1e-6))
    return part[train].mean(0), np.maximum(part[train].std(0), 1e-3)


def inputs(work: Path, steps: int = 3000, fits: int = 3) -> dict:
    """Per task: each :data:`INPUT_SETS` row's held-out and training action error (normalised actions, the
    ``demos`` scale) of an MLP (2 x 256, ReLU, AdamW 1e-3, batch 256, ``steps`` steps, the last weights) on
    the frames of the table's training / held-out demos (``run_fbi``'s split), over ``fits`` seeds; and the
    error of the training mean. An input that lowers the training error and not the held-out one carries
    nothing about the action that these demos generalise."""
    import torch
    import zarr

    out = {}
    for task in TASKS:
        tdir = work / SHORT[task]
        if not (tdir / "run_fbi" / "meta.json").exists():
            continue
        z, _, _ = _actions(work, task)
        root = zarr.open_group(str(tdir / "dataset.zarr"), mode="r")
        data, ends = root["data"], root["meta"]["episode_ends"][:]
        episode = np.repeat(np.arange(len(ends)), np.diff(np.r_[0, ends]))
        first = np.zeros(len(episode), bool)
        first[np.r_[0, ends[:-1]]] = True
        meta = json.loads((tdir / "run_fbi" / "meta.json").read_text())
        train, held = np.isin(episode, meta["train_episodes"]), np.isin(episode, meta["val_episodes"])
        train_frames = np.flatnonzero(train)
        y = torch.tensor(z, dtype=torch.float32)
        rows = {"training mean": {"held_out": float(((z[held] - z[train].mean(0)) ** 2).mean())}}
        print(task, f"training mean: held-out {rows['training mean']['held_out']:.4f}", flush=True)
        for name, keys in INPUT_SETS.items():
            if missing := [k for k in keys if k not in data and k != "tactile_change"]:
                print(task, f"{name}: the store has no {missing}: skipped", flush=True)
                continue
            parts = [_frame_input(data, k, first) for k in keys]
            scaled = [(f - mu) / sd for k, f in zip(keys, parts) for mu, sd in [_input_scale(k, f, train)]]
            x = torch.tensor(np.concatenate(scaled, 1), dtype=torch.float32)
            errs = []
            for seed in range(fits):
                torch.manual_seed(seed)
                rng = np.random.default_rng(seed)
                net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], 256), torch.nn.ReLU(), torch.nn.Linear(256, 256),
                                          torch.nn.ReLU(), torch.nn.Linear(256, y.shape[1]))
                opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=1e-4)
                for _ in range(steps):
                    b = torch.from_numpy(rng.choice(train_frames, 256))
                    loss = ((net(x[b]) - y[b]) ** 2).mean()
                    opt.zero_grad()
                    loss.backward()
                    opt.step()
                with torch.no_grad():
                    errs.append([float(((net(x[m]) - y[m]) ** 2).mean()) for m in (held, train)])
            e = np.asarray(errs)
            rows[name] = {"held_out": float(e[:, 0].mean()), "held_out_std": float(e[:, 0].std()),
                          "train": float(e[:, 1].mean()), "inputs": int(x.shape[1])}
            print(task, f"{name}: held-out {e[:, 0].mean():.4f} ± {e[:, 0].std():.4f}, training {e[:, 1].mean():.4f}"
                  f" ({x.shape[1]} inputs)", flush=True)
        out[task] = rows
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("what", choices=("demos", "samples", "execution", "replan", "smooth-demos", "precision", "inputs"))
    p.add_argument("--work", type=Path, default=ROOT / "runs" / "table", help="the table's work folder")
    p.add_argument("--ema", type=float, default=1.0, help="replan: weight of the newest action (1: off)")
    p.add_argument("--execute-steps", type=int, default=4, help="replan: actions run from each chunk")
    p.add_argument("--noise-mm", type=float, nargs="+", default=[0.5, 1.0, 2.0],
                   help="precision: noise levels (mm) of the object's position")
    p.add_argument("--episodes", type=int, default=20, help="precision: closed-loop episodes per seed")
    p.add_argument("--steps", type=int, default=3000, help="inputs: training steps of each fit")
    p.add_argument("--fits", type=int, default=3, help="inputs: fits (seeds) per input set")
    p.add_argument("--json", type=Path, help="write the figures here too")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    a = p.parse_args(argv)
    import torch

    torch.set_num_threads(a.threads)
    if a.what not in ("execution", "smooth-demos") and not (a.work / "stages").is_dir():
        p.exit(1, f"table_diagnostics: error: {a.work}: not a paper_table work folder (no stages/)\n")
    res = {"demos": lambda: demos(a.work), "samples": lambda: samples(a.work), "execution": execution,
           "replan": lambda: replan(a.work, a.ema, a.execute_steps), "smooth-demos": lambda: smooth_demos(a.work),
           "precision": lambda: precision(a.work, a.noise_mm, a.episodes),
           "inputs": lambda: inputs(a.work, a.steps, a.fits)}[a.what]()
    if a.json:
        a.json.write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
