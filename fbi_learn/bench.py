"""``fbi-learn bench``: batch-1 latency per component and end to end, 1-step shortcut vs 10-step DDIM.

Component rows take inputs already on the device; end-to-end rows start from host
tensors and end with the action sequence (or contact map) back on the host, so they
include the transfers. On CUDA the end-to-end pipelines are also captured as CUDA graphs
(static buffers, pinned host inputs), which removes the per-kernel launch cost that
dominates at batch 1; a failed capture is reported in its row, the eager rows stay. Each row: ``warmup`` untimed calls, then ``iters`` timed calls,
each bracketed by ``torch.cuda.synchronize`` on CUDA; the median is reported. Timings
do not depend on the weights, so a policy run without ``policy.flow2tactile_run`` is
benchmarked in vision-only mode with a freshly initialised Flow2Tactile (marked).
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .config import BenchConfig, Flow2TactileConfig, GenerativeConfig
from .evaluate import format_table
from .flow2tactile import Flow2Tactile
from .generative import sample
from .normalize import MinMaxNormalizer
from .train import load_run, resolve_device


def time_call(fn: Callable[[], Any], device: torch.device, warmup: int, iters: int) -> tuple[float, float]:
    """(median, mean) wall time of ``fn`` in ms."""
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    for _ in range(warmup):
        fn()
    sync()
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(times)), float(np.mean(times))


def _random_batch(shapes: dict[str, list[int]], norm: MinMaxNormalizer, gen: torch.Generator
                  ) -> dict[str, torch.Tensor]:
    """A batch-1 raw window with per-frame ``shapes`` (store key -> shape), values in the training ranges."""
    keys = list(shapes)

    def uniform(shape: list[int], key: str | None) -> torch.Tensor:
        u = torch.rand(1, *shape, generator=gen) * 2 - 1
        return norm.unnormalize(key, u) if key in norm else u

    b: dict[str, torch.Tensor] = {}
    if "point_cloud" in keys:
        b["point_cloud"] = uniform([2, *shapes["point_cloud"]], "point_cloud")
    if "point_flow" in keys:
        b["flow"] = uniform(shapes["point_flow"], "point_flow")
    if "state" in keys:
        b["state"] = uniform([2, *shapes["state"]], "state")
    if "goal_point_cloud" in keys:
        b["goal"] = uniform(shapes["goal_point_cloud"], "point_cloud")
    for k in ("tactile", "tactile_link"):
        if k in keys:
            b[k] = (torch.rand(1, 2, *shapes[k], generator=gen) > 0.8).float()
    if "tactile_force" in keys:
        b["tactile_force"] = torch.rand(1, 2, *shapes["tactile_force"], generator=gen)
    if "keypoints" in keys:
        b["keypoints"] = uniform([2, *shapes["keypoints"]], "point_cloud")
    return b


def _fresh_flow2tactile(meta: dict[str, Any], norm: MinMaxNormalizer, device: torch.device) -> Flow2Tactile:
    """Untrained default Flow2Tactile with the policy run's K and Np (timing only)."""
    stats = {"point_cloud": (norm.stats["point_cloud"][0].tolist(), norm.stats["point_cloud"][1].tolist()),
             "point_flow": ([-0.01] * 3, [0.01] * 3)}
    dims = {"n_keypoints": meta["shapes"]["tactile"][0], "n_points": meta["shapes"]["point_cloud"][0]}
    torch.manual_seed(0)
    return Flow2Tactile(Flow2TactileConfig(), GenerativeConfig(), dims, MinMaxNormalizer(stats)).to(device).eval()


def make_untrained_runs(out: str | Path, preset: str | None = BenchConfig.preset, n_keypoints: int = 456,
                        n_points: int = 1024, n_goal: int = 256, state_dim: int = 24, action_dim: int = 20
                        ) -> Path:
    """Write ``out/flow2tactile`` and ``out/policy`` (vision-only, linked) with freshly initialised
    weights and Shadow-Hand-like shapes, for latency before any dataset exists. Returns the policy run."""
    from .config import make_config
    from .train import build_model, save_model

    out = Path(out)
    norm = MinMaxNormalizer({"state": ([-1.0] * state_dim, [1.0] * state_dim),
                             "action": ([-1.0] * action_dim, [1.0] * action_dim),
                             "point_cloud": ([-0.2] * 3, [0.2] * 3), "point_flow": ([-0.01] * 3, [0.01] * 3)})
    shapes = {"point_cloud": [n_points, 3], "point_flow": [n_points, 3], "keypoints": [n_keypoints, 3],
              "tactile": [n_keypoints], "state": [state_dim], "action": [action_dim], "goal_point_cloud": [n_goal, 3]}
    f2t_cfg = make_config(preset, model="flow2tactile")
    pol_cfg = make_config(preset, [f"policy.flow2tactile_run={out / 'flow2tactile'}"], model="policy")
    for name, cfg in (("flow2tactile", f2t_cfg), ("policy", pol_cfg)):
        torch.manual_seed(cfg.seed)
        dims = ({"n_keypoints": n_keypoints, "n_points": n_points} if name == "flow2tactile" else
                {"state_dim": state_dim, "action_dim": action_dim, "tactile_dim": n_keypoints,
                 "horizon": cfg.data.horizon, "n_action_steps": cfg.data.n_action_steps})
        model = build_model(cfg, dims, norm)
        save_model(out / name, model, cfg, {"dims": dims, "data": "untrained", "train_episodes": [],
                                            "val_episodes": [], "shapes": shapes, "untrained": True})
    return out / "policy"


def _pipeline(f2t: Flow2Tactile | None, policy: Any, gen_cfg: GenerativeConfig, vision_only: bool,
              shape: tuple[int, ...]) -> Callable[..., torch.Tensor]:
    """Device-side inference ``fn(inputs, noise_flow, noise_action) -> actions (1, H, A)`` with explicit
    noise, so the same function runs eagerly and under CUDA-graph capture."""
    def fn(inp: dict[str, torch.Tensor], noise_flow: torch.Tensor, noise_act: torch.Tensor) -> torch.Tensor:
        tactile = None
        if vision_only:
            nb = f2t.preprocess(inp)
            flow = sample(f2t, f2t.condition(nb), noise_flow.shape, f2t.gen, x0=noise_flow)
            tactile = (torch.sigmoid(f2t.search_logits(nb, flow)) > f2t.thresholds["flow"]).float()
        p = policy.preprocess(inp, tactile=tactile)
        x = sample(policy, policy.condition(p), shape, gen_cfg, x0=noise_act)
        return policy.normalizer.unnormalize("action", x)
    return fn


def _cuda_graph(fn: Callable[..., torch.Tensor], static_in: dict[str, torch.Tensor], noise_flow: torch.Tensor,
                noise_act: torch.Tensor) -> Callable[[dict[str, torch.Tensor]], torch.Tensor]:
    """Capture ``fn`` on static device buffers; the returned call copies pinned host inputs in,
    replays the graph and copies the actions out."""
    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side):
        for _ in range(3):
            fn(static_in, noise_flow, noise_act)
    torch.cuda.current_stream().wait_stream(side)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph, stream=side):  # the warm-up's stream: Warp knows it already
        out = fn(static_in, noise_flow, noise_act)

    def run(host: dict[str, torch.Tensor]) -> torch.Tensor:
        for k, v in host.items():
            static_in[k].copy_(v, non_blocking=True)
        graph.replay()
        return out.cpu()
    return run


@torch.no_grad()
def bench(run_dir: str | Path, device: str = "cpu", warmup: int = BenchConfig.warmup, iters: int = BenchConfig.iters,
          seed: int = 0) -> dict[str, Any]:
    """Latency table of a run (rows: name, median_ms, mean_ms, note); also written to bench.json."""
    run = Path(run_dir)
    dev = resolve_device(device)
    model, cfg, meta = load_run(run, dev)
    gen = torch.Generator().manual_seed(seed)
    rows: list[dict[str, Any]] = []

    def add(name: str, fn: Callable[[], Any], note: str = "") -> float:
        med, mean = time_call(fn, dev, warmup, iters)
        rows.append({"component": name, "median_ms": med, "mean_ms": mean, "note": note})
        return med

    f2t, f2t_note, policy = None, "", None
    if cfg.model == "flow2tactile":
        f2t = model
    else:
        policy = model
        if cfg.policy.tactile == "tactile":
            if cfg.policy.flow2tactile_run:
                f2t, _, _ = load_run(cfg.policy.flow2tactile_run, dev)
            else:
                f2t, f2t_note = _fresh_flow2tactile(meta, model.normalizer, dev), "untrained Flow2Tactile"
    shapes = dict(meta["shapes"])
    shapes.setdefault("point_flow", shapes["point_cloud"])
    if f2t is not None:
        shapes.setdefault("keypoints", [f2t.dims["n_keypoints"], 3])
    raw = _random_batch(shapes, model.normalizer, gen)
    on_dev = {k: v.to(dev) for k, v in raw.items()}

    if f2t is not None:
        nb = f2t.preprocess(on_dev)
        flow_n = f2t.predict_flow(nb)
        add("flow (1-step shortcut)", lambda: f2t.predict_flow(nb), f2t_note)
        add("tactile search", lambda: torch.sigmoid(f2t.search_logits(nb, flow_n)) > f2t.thresholds["flow"], f2t_note)
        add("Flow2Tactile end to end", lambda: f2t.predict_tactile(raw).cpu(), f2t_note)
    if policy is not None:
        shortcut = dataclasses.replace(policy.gen, objective="shortcut", sample_steps=1)
        ddim = dataclasses.replace(policy.gen, objective="ddim")
        pnb = policy.preprocess(on_dev)
        cond = policy.condition(pnb)
        shape = (1, policy.dims["horizon"], policy.dims["action_dim"])
        add("fusion (encoders + fusion)", lambda: policy.condition(pnb))
        one = add("policy 1-step shortcut", lambda: sample(policy, cond, shape, shortcut, device=dev))
        ten = add("policy 10-step DDIM", lambda: sample(policy, cond, shape, ddim, device=dev))
        rows[-1]["note"] = f"{ten / one:.1f}x the 1-step policy"

        flow_shape = (1, shapes["point_cloud"][0], 3)
        noise_flow = (f2t.flow_x0(flow_shape, gen) if f2t is not None else torch.zeros(flow_shape)).to(dev)
        noise_act = torch.randn(shape, generator=gen).to(dev)
        modes = ([("visuotactile (1-step)", shortcut, False)] if cfg.policy.tactile != "none" else [])
        if f2t is not None:
            modes += [("vision-only (1-step)", shortcut, True), ("vision-only (10-step DDIM)", ddim, True)]
        eager: dict[str, float] = {}
        for name, gen_cfg, vision_only in modes:
            fn = _pipeline(f2t, policy, gen_cfg, vision_only, shape)
            note = f2t_note if vision_only else ""
            eager[name] = add(f"end to end {name}", lambda fn=fn: fn({k: v.to(dev) for k, v in raw.items()},
                                                                    noise_flow, noise_act).cpu(), note)
            if dev.type == "cuda":
                try:
                    graphed = _cuda_graph(fn, on_dev, noise_flow, noise_act)
                    pinned = {k: v.pin_memory() for k, v in raw.items()}
                    add(f"end to end {name}, CUDA graph", lambda g=graphed, p=pinned: g(p), note)
                except Exception as e:  # capture is an optimisation: report why it failed, keep the eager rows
                    rows.append({"component": f"end to end {name}, CUDA graph", "median_ms": float("nan"),
                                 "mean_ms": float("nan"), "note": f"capture failed: {type(e).__name__}: {e}"[:160]})
        if "vision-only (1-step)" in eager:
            ratio = eager["vision-only (10-step DDIM)"] / eager["vision-only (1-step)"]
            row = next(r for r in rows if r["component"] == "end to end vision-only (10-step DDIM)")
            row["note"] = (f2t_note + "; " if f2t_note else "") + f"{ratio:.1f}x the 1-step pipeline"
    device_name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu"
    result = {"device": device_name, "warmup": warmup, "iters": iters, "rows": rows,
              "untrained": bool(meta.get("untrained")),
              "text": format_table(rows, ["component", "median_ms", "mean_ms", "note"])}
    (run / "bench.json").write_text(json.dumps(result, indent=1) + "\n")
    return result
