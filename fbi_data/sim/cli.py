"""``fbi-data rollout``: simulate scripted Shadow Hand episodes into an fbi-rl file."""

from __future__ import annotations

import json
import time

from fbi_data.cli import positive_int
from fbi_data.sim.config import RolloutConfig


def register(sub) -> None:
    d = RolloutConfig()
    p = sub.add_parser(
        "rollout",
        help="simulate scripted hand-object episodes (MuJoCo) into an fbi-rl file",
        description="Simulate episodes in MuJoCo: palm up, the object resting in the hand, the fingers driven "
        "by a smooth exploratory scripted policy within joint limits. Writes the full fbi-rl format "
        "(hand_qpos, object_pose, qpos/qvel/ctrl, actions, goal_pose, model_xml). Deterministic for a seed.",
    )
    p.add_argument("--hand", default=d.hand, help=f"hand registry name or MJCF / URDF file (default {d.hand})")
    p.add_argument("--object", default=d.object, help=f"object name or mesh path (default {d.object})")
    p.add_argument("--object-scale", type=float, default=d.object_scale, help="uniform object scale (default 1)")
    p.add_argument("--episodes", type=positive_int, default=d.episodes,
                   help=f"number of episodes (default {d.episodes})")
    p.add_argument("--steps", type=positive_int, default=d.steps, help=f"frames per episode (default {d.steps})")
    p.add_argument("--seed", type=int, default=d.seed, help=f"random seed (default {d.seed})")
    p.add_argument("--control-hz", type=float, default=d.control_hz, help=f"control rate in Hz (default {d.control_hz:g})")
    p.add_argument("--no-table", action="store_true", help="simulate without the ground plane")
    p.add_argument("--out", required=True, help="output .h5 path")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    from fbi_data.output import check_output_file

    check_output_file(args.out, args.overwrite)  # before the simulation, not after it
    cfg = RolloutConfig(
        hand=args.hand,
        object=args.object,
        object_scale=args.object_scale,
        episodes=args.episodes,
        steps=args.steps,
        seed=args.seed,
        control_hz=args.control_hz,
        table=not args.no_table,
    )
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
