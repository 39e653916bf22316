"""``fbi-data rollout``: simulate scripted Shadow Hand episodes into an fbi-rl file."""

from __future__ import annotations

import json
import time

from fbi_data.cli import direction, positive_int
from fbi_data.config import add_config_arguments, config_from_arguments, field_docs
from fbi_data.sim.config import RolloutConfig

#: the RolloutConfig fields the command line sets (the others keep their defaults)
OPTIONS = ["hand", "object", "object_scale", "episodes", "steps", "seed", "control_hz", "table"]


def register(sub) -> None:
    p = sub.add_parser(
        "rollout",
        help="simulate scripted hand-object episodes (MuJoCo) into an fbi-rl file",
        description="Simulate episodes in MuJoCo: palm up, the object resting in the hand, the fingers driven "
        "by a smooth exploratory scripted policy within joint limits. Writes the full fbi-rl format "
        "(hand_qpos, object_pose, qpos/qvel/ctrl, actions, goal_pose, model_xml). Deterministic for a seed.",
    )
    add_config_arguments(p, RolloutConfig, OPTIONS, types_={"episodes": positive_int, "steps": positive_int})
    p.add_argument("--palm-normal", type=direction, help=f"{field_docs(RolloutConfig)['palm_normal']} E.g. 0,0,1.")
    p.add_argument("--out", required=True, help="output .h5 path")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    from fbi_data.output import check_output_file

    check_output_file(args.out, args.overwrite)  # before the simulation, not after it
    cfg = config_from_arguments(RolloutConfig, args, OPTIONS, palm_normal=args.palm_normal)
    from fbi_data.sim.rollout import rollout
    from fbi_data.trajectory.validate import validate_file

    t0 = time.perf_counter()
    summary = rollout(cfg, args.out, progress=not args.quiet, overwrite=args.overwrite)
    summary["seconds"] = time.perf_counter() - t0
    report = validate_file(args.out)
    summary["valid"] = report.ok
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(
            f"wrote {summary['file']}: {summary['episodes']} episodes, {summary['frames']} frames "
            f"in {summary['seconds']:.1f} s\n"
            f"  frames with a hand-object contact (MuJoCo): {100 * summary['contact_fraction']:.1f} %\n"
            f"  mean object travel per episode: {1000 * summary['object_travel_m']:.1f} mm\n"
            f"  episodes where the object fell: {summary['dropped']}\n"
            f"  links that touched the object: {', '.join(s.replace('robot0:', '') for s in summary['links_touched'])}"
        )
        print(report.format())
    return 0 if report.ok else 1
