"""Environment steps per second: the CPU in-hand env (one process) and the batched MuJoCo Warp env.

    python benchmarks/env_throughput.py --device cuda                      # N = 1, 64, 1024, 4096
    python benchmarks/env_throughput.py --device cpu --worlds 1 4 --steps 5

Both run the same model with uniform random actions in [-1, 1], resets included (the Warp
env autoresets from its bank of settled states, the CPU env settles 0.4 s per reset). An env
step is one control period (20 physics steps of 2 ms). "setup" is the Warp env's construction, split into
its parts: "scene" (the CPU env's model built, Warp started), "model" (the MjModel and MjData put on the device), "kernels" (mujoco_warp's modules compiled in
parallel, or loaded from Warp's kernel cache, and the first physics step), "capture" (the CUDA graph of a
control period) and "bank" (the settled start states). The first Warp row of a run pays the compilation
on a cold cache (``~/.cache/warp``, or ``WARP_CACHE_PATH``); the later rows and later runs load it.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from fbi_data.envs.inhand_warp import WarpConfig, make_warp_env  # noqa: E402
from pipelines.evaluate import env_steps_per_second  # noqa: E402


@dataclass
class BenchConfig:
    """What to measure (defaults in one place)."""

    env: str = "inhand-push"
    device: str = "cuda"
    worlds: list[int] = field(default_factory=lambda: [1, 64, 1024, 4096])
    steps: int = 100
    """timed env steps per Warp configuration (after 3 untimed ones)"""
    cpu_steps: int = 500
    """timed steps of the CPU env"""
    seed: int = 0


def warp_steps_per_second(cfg: BenchConfig, n: int) -> tuple[float, float, float, dict[str, float]]:
    """(env steps/s over all worlds, ms per batched step, setup s, setup s by part) of the Warp env with ``n``
    worlds."""
    t0 = time.perf_counter()
    env = make_warp_env(cfg.env, WarpConfig(num_envs=n, device=cfg.device, seed=cfg.seed, bank_size=n))
    env.reset(seed=cfg.seed)
    setup = time.perf_counter() - t0
    gen = torch.Generator(device=env.device).manual_seed(cfg.seed)
    actions = lambda: 2 * torch.rand((n, env.act_dim), generator=gen, device=env.device) - 1  # noqa: E731
    for _ in range(3):
        env.step(actions())
    t0 = time.perf_counter()
    for _ in range(cfg.steps):
        env.step(actions())
    if env.device.type == "cuda":
        torch.cuda.synchronize(env.device)
    dt = time.perf_counter() - t0
    parts = dict(env.setup_s)
    env.close()
    return n * cfg.steps / dt, 1000 * dt / cfg.steps, setup, parts


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    d = BenchConfig()
    p.add_argument("--env", default=d.env)
    p.add_argument("--device", default=d.device, help="Warp device: cuda, cuda:1, cpu")
    p.add_argument("--worlds", type=int, nargs="+", default=d.worlds)
    p.add_argument("--steps", type=int, default=d.steps)
    p.add_argument("--cpu-steps", type=int, default=d.cpu_steps)
    cfg = BenchConfig(**vars(p.parse_args(argv)))
    torch.set_num_threads(1)
    rows = [("CPU MuJoCo (1 process)", "cpu", 1, env_steps_per_second(cfg.env, cfg.cpu_steps), None, None, {})]
    for n in cfg.worlds:
        sps, ms, setup, parts = warp_steps_per_second(cfg, n)
        rows.append(("MuJoCo Warp", cfg.device, n, sps, ms, setup, parts))
        print(f"  {n} worlds: {sps:,.0f} env steps/s, setup {setup:.1f} s "
              + " ".join(f"{k} {v:.1f}" for k, v in parts.items()), flush=True)
    name = torch.cuda.get_device_name() if cfg.device.startswith("cuda") else "CPU"
    print(f"{cfg.env}, {name}: env steps/s, random actions, resets included")
    print("| env | device | worlds | env steps/s | ms per step | setup s | scene | model | kernels | capture | bank |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    cell = lambda x, f: "" if x is None else format(x, f)  # noqa: E731
    for env, dev, n, sps, ms, setup, parts in rows:
        split = " | ".join(cell(parts.get(k), ".1f") for k in ("scene", "model", "kernels", "capture", "bank"))
        print(f"| {env} | {dev} | {n} | {sps:,.0f} | {cell(ms, '.1f')} | {cell(setup, '.1f')} | {split} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
