"""``fbi-learn eval``: held-out metrics of a run, written as JSON, CSV and a PNG beside it.

Flow2Tactile runs: contact accuracy / precision / recall / F1 / IoU of the vision-only
prediction (one-step flow, then search) against the search on GT flow (oracle), the
PC->Tactile baseline, nearest neighbour (the tactile of the training frame whose
keypoint configuration is closest) and all-zero, in one table; the learned ones at the
fixed threshold and, when the run was calibrated, at their thresholds chosen on the
training episodes.
Policy runs: action MSE per horizon step (normalised units) for the visuotactile mode
(dataset tactile) and, when ``policy.flow2tactile_run`` is set, the vision-only mode.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .config import EvalConfig
from .dataset import WindowDataset, open_store, required_keys
from .flow2tactile import contact_probabilities
from .metrics import contact_metrics
from .train import load_run, resolve_device


def format_table(rows: list[dict[str, Any]], columns: list[str]) -> str:
    """Fixed-width text table; floats with 4 significant digits."""
    def cell(v: Any) -> str:
        return f"{v:.4g}" if isinstance(v, float) else str(v)
    cells = [[cell(r.get(c, "")) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
    line = lambda vals: "  ".join(v.ljust(w) for v, w in zip(vals, widths))  # noqa: E731
    return "\n".join([line(columns), line(["-" * w for w in widths])] + [line(r) for r in cells])


def _eval_windows(store_path: str, meta: dict[str, Any], keys: tuple[str, ...], horizon: int,
                  optional: tuple[str, ...] = ()) -> tuple[WindowDataset, bool]:
    """Held-out windows: the run's validation episodes on its own store, else every episode."""
    store = open_store(store_path, keys, optional)
    same = Path(store_path).resolve() == Path(meta["data"]).resolve()
    eps = np.asarray(meta["val_episodes"]) if same else np.arange(store.n_episodes)
    return WindowDataset(store, eps, horizon), same


def nearest_neighbour_tactile(train_kp: torch.Tensor, train_tactile: torch.Tensor, query_kp: torch.Tensor,
                              chunk: int = 4096) -> torch.Tensor:
    """Tactile (B, K) of the training frame (N, K, 3) whose keypoints are nearest (L2) to each query (B, K, 3)."""
    flat = train_kp.flatten(1)
    best_d = torch.full((query_kp.shape[0],), float("inf"))
    best_i = torch.zeros(query_kp.shape[0], dtype=torch.long)
    q = query_kp.flatten(1)
    for s in range(0, flat.shape[0], chunk):
        d, i = torch.cdist(q, flat[s:s + chunk]).min(dim=1)
        better = d < best_d
        best_d = torch.where(better, d, best_d)
        best_i = torch.where(better, i + s, best_i)
    return train_tactile[best_i]


def evaluate(run_dir: str | Path, data: str | Path | None = None, device: str = "cpu", batch_size: int = EvalConfig.batch_size,
             seed: int = 0, env: str | None = None, plot: bool = True) -> dict[str, Any]:
    """Evaluate a run on held-out episodes; writes eval.json, eval.csv and eval.png into ``run_dir``."""
    if env is not None:
        raise ValueError("closed-loop evaluation runs through fbi_learn.closed_loop.closed_loop (fbi-learn eval --env)")
    run = Path(run_dir)
    dev = resolve_device(device)
    model, cfg, meta = load_run(run, dev)
    data = str(data or meta["data"])
    if cfg.model == "flow2tactile":
        result = _eval_flow2tactile(model, cfg, meta, data, dev, batch_size, seed)
    else:
        result = _eval_policy(model, cfg, meta, data, dev, batch_size, seed)
    (run / "eval.json").write_text(json.dumps({k: v for k, v in result.items() if not k.startswith("_")},
                                              indent=1) + "\n")
    with open(run / "eval.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=result["columns"])
        w.writeheader()
        w.writerows(result["table"])
    if plot:
        result["_plot"](run / "eval.png")
    return result


@torch.no_grad()
def _eval_flow2tactile(model, cfg, meta, data, dev, batch_size, seed) -> dict[str, Any]:
    ds, same = _eval_windows(data, meta, required_keys("flow2tactile"), cfg.data.horizon, ("point_segment",))
    train_store = ds.store if same else (open_store(meta["data"], ("keypoints", "tactile"))
                                         if Path(meta["data"]).exists() else None)
    gen = torch.Generator(device=dev).manual_seed(seed)
    probs = contact_probabilities(model, ds, batch_size, gen)
    gt, kp = probs["gt"], probs["keypoints"]
    fixed = cfg.flow2tactile.threshold
    names = {"flow": "Flow2Tactile (vision-only)", "gt_flow": "Flow2Tactile (GT flow, oracle)", "pc": "PC->Tactile"}
    preds, thresholds = {}, {}
    for src, name in names.items():
        preds[name], thresholds[name] = probs[src] > fixed, fixed
        if model.calibrated:  # thresholds chosen on the training episodes
            cal_name = f"{name}, calibrated"
            preds[cal_name], thresholds[cal_name] = probs[src] > model.thresholds[src], model.thresholds[src]
    if train_store is not None:
        frames = np.concatenate([np.arange(*train_store.episode_range(e)) for e in meta["train_episodes"]])
        preds["nearest neighbour"] = nearest_neighbour_tactile(
            torch.from_numpy(train_store.arrays["keypoints"][frames]),
            torch.from_numpy(train_store.arrays["tactile"][frames] > 0), kp)
    preds["all-zero"] = torch.zeros_like(gt)
    table = [{"method": name, "threshold": thresholds.get(name, ""), **contact_metrics(p, gt)}
             for name, p in preds.items()]
    columns = ["method", "threshold", "accuracy", "precision", "recall", "f1", "iou", "contact_rate"]

    def plot(path: Path) -> None:
        from fbi_data.pictures.evaluation import draw_contact_windows

        thr = model.thresholds["flow"]
        draw_contact_windows(path, ds.store.attrs, gt.numpy(), (probs["flow"] > thr).numpy(),
                             f"Flow2Tactile (vision-only) at threshold {thr:.2f} vs ground truth, held-out windows")

    return {"model": "flow2tactile", "data": data, "n_windows": len(ds), "episodes": ds.episodes.tolist(),
            "flow_epe_mm": float(probs["epe"].mean() * 1e3), "flow_zero_epe_mm": float(probs["epe_zero"].mean() * 1e3),
            **({"object_flow_epe_mm": float(probs["epe_object"].nanmean() * 1e3),
                "object_flow_zero_epe_mm": float(probs["epe_zero_object"].nanmean() * 1e3)} if "epe_object" in probs else {}),
            "table": table, "columns": columns,
            "text": format_table(table, columns), "_plot": plot}


@torch.no_grad()
def _eval_policy(model, cfg, meta, data, dev, batch_size, seed) -> dict[str, Any]:
    f2t = None
    keys = required_keys("policy", cfg.policy.tactile, cfg.policy.uses_segment)
    if cfg.policy.flow2tactile_run and cfg.policy.tactile == "tactile":
        f2t, _, _ = load_run(cfg.policy.flow2tactile_run, dev)
        keys = tuple(dict.fromkeys(keys + required_keys("flow2tactile")))
    ds, _ = _eval_windows(data, meta, keys, cfg.data.horizon)
    gen = torch.Generator(device=dev).manual_seed(seed)
    norm = model.normalizer
    sq: dict[str, list[torch.Tensor]] = {"visuotactile": []} if cfg.policy.tactile != "none" else {"vision": []}
    if f2t is not None:
        sq["vision-only"] = []
    first = next(iter(sq))
    groups = {"clouds and goal": ("point_cloud", "goal", "segment"), "state": ("state",)}
    if cfg.policy.tactile != "none":
        groups["tactile"] = (cfg.policy.tactile,)
    shuffled: dict[str, list[torch.Tensor]] = {g: [] for g in groups}
    for s in range(0, len(ds), batch_size):
        batch = ds.batch(np.arange(s, min(s + batch_size, len(ds))))
        gt = norm.normalize("action", batch["action"].to(dev))
        b = len(gt)
        other = torch.roll(torch.arange(b), b // 2)  # another window's inputs for every window (b >= 2)
        for g, keys_g in groups.items() if b >= 2 else ():
            mixed = {k: v[other] if k in keys_g else v for k, v in batch.items()}
            pred = model.predict_action(mixed, gen)["action_pred"]
            shuffled[g].append((norm.normalize("action", pred) - gt).pow(2).mean(-1).cpu())
        for mode in sq:
            tactile = None
            if mode == "vision-only":
                tactile = (f2t.predict_tactile(batch, gen) > f2t.thresholds["flow"]).float()
            pred = model.predict_action(batch, gen, tactile=tactile)["action_pred"]
            sq[mode].append((norm.normalize("action", pred) - gt).pow(2).mean(-1).cpu())  # (B, H)
    per_step = {m: torch.cat(v).mean(0) for m, v in sq.items()}
    n_exec = cfg.data.n_action_steps
    table = [{"step": h, **{m: float(v[h]) for m, v in per_step.items()}} for h in range(cfg.data.horizon)]
    columns = ["step", *per_step]
    summary = {m: {"mse_all": float(v.mean()), "mse_executed": float(v[1:1 + n_exec].mean())}
               for m, v in per_step.items()}
    # how much each input matters: the executed actions' error with that input taken from another window
    summary[first]["input_reliance"] = {
        g: float(torch.cat(v).mean(0)[1:1 + n_exec].mean()) / max(summary[first]["mse_executed"], 1e-12)
        for g, v in shuffled.items() if v}

    def plot(path: Path) -> None:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(figsize=(6, 3.5))
        for m, v in per_step.items():
            ax.plot(v.numpy(), marker="o", label=m)
        ax.axvspan(1, n_exec, color="0.9", label="executed")
        ax.set_xlabel("horizon step")
        ax.set_ylabel("action MSE (normalised)")
        ax.legend()
        fig.tight_layout()
        fig.savefig(path, dpi=100)
        plt.close(fig)

    return {"model": "policy", "data": data, "n_windows": len(ds), "episodes": ds.episodes.tolist(),
            "objective": cfg.gen.objective, "summary": summary, "table": table, "columns": columns,
            "text": format_table(table, columns), "_plot": plot}
