"""Flow2Tactile's held-out contact F1 against its step budget, on more demos than the table uses (issue 19, part 3).

    python pipelines/flow2tactile_scale.py --task inhand-push --demos 300 --work runs/f2t_push300 \
        --preset tiny --steps 1500 4500 9000

Collects ``--demos`` successful demos of the shipped agent and replays them as the medium table does
(``pipelines/paper_table.py``, ``--config medium``: same horizon, points, learner settings and seed, so the
same 80/20 episode split rule), then fits Flow2Tactile with ``--preset`` to each of ``--steps`` in turn: each longer fit
resumes the shorter one's last checkpoint (with the default constant rate after the warm-up this is
the longer run itself; a cosine schedule is fitted to one count at a time) and is calibrated and evaluated on the held-out demos when it reaches its count.
Every stage is recorded in ``WORK/stages`` and skipped on a rerun; two presets can run at once in the
same ``--work`` (one ``--threads 1`` process each) once the data stages have finished. Prints, and
writes to ``WORK/f1_NAME.md``, the calibrated F1 of vision-only, the GT-flow oracle and PC->Tactile
and vision-only's lead over PC->Tactile, per step count.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from fbi_data.config import override_value  # noqa: E402
from pipelines.paper_table import (  # noqa: E402
    CONFIGS,
    F2T_SCALE_ROWS,
    SHORT,
    StageError,
    Stages,
    collect_demos,
    demo_horizon,
    fit_run,
    flow2tactile_report,
    replay_demos,
    scale_f1,
)


def f1_rows(report: dict) -> dict[str, float]:
    """Calibrated held-out F1 per source of one ``flow2tactile_report``, and vision-only's lead."""
    row = scale_f1(report)
    return row | {"lead": row["vision-only"] - row["PC->Tactile"]}


def format_rows(task: str, preset: str, rows: dict[int, dict[str, float]], n_windows: dict[int, int]) -> str:
    head = f"| {SHORT[task]}, `{preset}` | " + " | ".join(F2T_SCALE_ROWS) + " | lead | held-out windows |"
    lines = [head, "| --- |" + " ---: |" * (len(F2T_SCALE_ROWS) + 2)]
    for steps, row in sorted(rows.items()):
        vals = " | ".join(f"{row[k]:.3f}" for k in F2T_SCALE_ROWS)
        lines.append(f"| {steps:,} steps | {vals} | {row['lead']:+.3f} | {n_windows[steps]} |")
    return "\n".join(lines)


def _override(item: str) -> tuple[str, Any]:
    """``KEY=VALUE`` with the value as ``fbi-learn fit --set`` reads it."""
    key, _, raw = item.partition("=")
    return key, override_value(raw)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", choices=sorted(CONFIGS), default="medium",
                   help="the table size whose points, learner settings and seed these fits take (smoke: CI)")
    p.add_argument("--task", choices=sorted(SHORT), default="inhand-push")
    p.add_argument("--demos", type=int, default=300, help="successful demos (a fifth held out)")
    p.add_argument("--work", required=True, help="working directory (a rerun resumes it)")
    p.add_argument("--preset", default="tiny", help="fbi-learn preset of Flow2Tactile (the table's learner settings over it)")
    p.add_argument("--steps", type=int, nargs="+", default=[1500, 4500], help="step counts, each fit resuming the last")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="config overrides over the table's learner settings (JSON values), e.g. train.precision=\"tf32\"")
    p.add_argument("--name", help="name of the run and its stages (default: the preset's); one per --set combination")
    p.add_argument("--device", default="cpu", help="torch device of the fits")
    p.add_argument("--data-only", action="store_true", help="collect and replay, then stop (before side-by-side fits)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (1 when two fits share 2 cores)")
    a = p.parse_args(argv)
    if a.threads:
        import torch

        torch.set_num_threads(a.threads)
    base = CONFIGS[a.config]
    cfg = replace(base, tasks=(a.task,), demos=a.demos, preset=a.preset, device=a.device,
                  learner={**base.learner, **dict(map(_override, a.overrides))})
    name = a.name or Path(a.preset).stem
    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    st = Stages(work)
    rl, store = work / "rl.h5", work / "dataset.zarr"
    try:
        st.run(f"collect {a.task}", collect_demos, a.task, rl, cfg, demo_horizon(cfg))
        st.run(f"replay {a.task}", replay_demos, rl, store, cfg.points)
        if a.data_only:
            return 0
        run = work / f"run_{name}"
        rows, n_windows = {}, {}
        for steps in sorted(a.steps):
            st.run(f"fit {name} {steps}", fit_run, store, run, "flow2tactile", replace(cfg, f2t_steps=steps), {})
            report = st.run(f"eval {name} {steps}", flow2tactile_report, run)
            rows[steps], n_windows[steps] = f1_rows(report), report["n_windows"]
    except StageError as exc:
        print(f"flow2tactile_scale: error: {exc}", file=sys.stderr)
        return 1
    text = format_rows(a.task, name, rows, n_windows)
    (work / f"f1_{name}.md").write_text(text + "\n")
    print("\n" + text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
