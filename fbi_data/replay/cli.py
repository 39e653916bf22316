"""``fbi-data replay`` and ``fbi-data inspect``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from fbi_data.cli import UserError, device_name, nonnegative_int, positive_int
from fbi_data.config import add_config_arguments, config_from_arguments, field_docs, load_config
from fbi_data.replay.config import ReplayConfig
from fbi_data.vision.config import CameraConfig


def _camera_arg(text: str):
    """``--camera`` value: a JSON object of CameraConfig fields, or a path to a JSON file holding one or a list."""
    try:
        doc = json.loads(Path(text).read_text()) if Path(text).is_file() else json.loads(text)
    except json.JSONDecodeError as exc:
        raise UserError(f"--camera: not JSON or a JSON file: {exc}") from None
    docs = doc if isinstance(doc, list) else [doc]
    try:
        return [load_config(CameraConfig, d, "--camera") for d in docs]
    except ValueError as exc:
        raise UserError(str(exc)) from None


def _sensor_layout(text: str) -> str:
    """``--sensor-layout`` value: a layout name or file; ``none`` disables the sensor readings."""
    return "" if text.lower() == "none" else text


#: ReplayConfig field paths -> the options that set them (types, defaults and help come from the
#: dataclass); the fields not listed, and the nested sections, come from --config or keep their defaults
PATHS = {"traj": "--traj", "out": "--out"}
HAND = {"hand": "--hand"}
SETTINGS = {
    "layout": "--layout",
    "sensor_layout": "--sensor-layout",
    "vision.num_points": "--points",
    "device": "--device",
    "workers": "--workers",
    "readers": "--readers",
    "executor": "--executor",
    "ray_address": "--ray-address",
}
MODE = {"resume": "--resume", "append": "--append", "overwrite": "--overwrite"}
STORE = {
    "zarr_format": "--zarr-format",
    "contact_geometry": "--contact-geometry",
    "write_frames": "--write-frames",
    "batch_frames": "--batch-frames",
    "progress": "--quiet",
}
OPTIONS = {**PATHS, **HAND, **SETTINGS, **MODE, **STORE}
#: checking types of options, so that a bad value is an argument error (exit 2) before any heavy import
TYPES = {"vision.num_points": positive_int, "device": device_name, "workers": positive_int, "readers": nonnegative_int,
         "write_frames": positive_int, "batch_frames": positive_int, "sensor_layout": _sensor_layout}


def register(sub) -> None:
    p = sub.add_parser(
        "replay",
        help="replay an fbi-rl file into a Zarr dataset (contact, point clouds, flow)",
        description="Replay trajectories: forward kinematics of the keypoint layout, Warp barrier contact at every "
        "keypoint (dense, link-wise, real-sensor model), partial point clouds from depth camera(s) with "
        "ground-truth flow, goal clouds; writes a DP3-compatible Zarr store episode by episode. Every option "
        "is a field of fbi_data.replay.ReplayConfig, with its default there; --config sets any field.",
    )
    add_config_arguments(p, ReplayConfig, PATHS)
    hand = p.add_mutually_exclusive_group()
    add_config_arguments(hand, ReplayConfig, HAND)
    hand.add_argument("--hand-model", dest="hand", metavar="FILE", default=argparse.SUPPRESS,
                      help="MJCF / URDF path of the hand overriding the file's 'hand' (the same field as --hand)")
    add_config_arguments(p, ReplayConfig, SETTINGS, types_=TYPES)
    p.add_argument("--camera", action="append", metavar="JSON",
                   help=f"{field_docs(ReplayConfig)['cameras']} A camera as JSON (CameraConfig fields) or a JSON file "
                        "of one or a list; repeat for several")
    add_config_arguments(p.add_mutually_exclusive_group(), ReplayConfig, MODE)
    add_config_arguments(p, ReplayConfig, STORE, types_=TYPES)
    p.add_argument("--config", metavar="FILE",
                   help="JSON object of ReplayConfig fields, nested sections included (vision, contact, link_contact, "
                        "sensor, cameras); read strictly, an unknown field is an error; options given here override it")
    p.set_defaults(func=run_replay)

    q = sub.add_parser(
        "inspect",
        help="summarise a dataset, draw one frame as a picture or an episode as a video",
        description="Print a summary of a replay dataset; with --png draw one frame: the posed hand and object "
        "from two sides with the keypoints in contact coloured by force, the camera's points with their flow "
        "and the goal cloud, and the tactile readings on a per-link map of the layout; with --video render "
        "every frame of an episode that way into an mp4.",
    )
    q.add_argument("dataset", help="Zarr store written by fbi-data replay")
    q.add_argument("--episode", type=int, default=0, help="episode index (default 0)")
    q.add_argument("--frame", type=int, help="frame within the episode (default: the frame with most contacts)")
    q.add_argument("--png", help="write the picture of that frame here")
    q.add_argument("--video", help="write the episode, frame by frame, to this mp4")
    q.add_argument("--quiet", action="store_true", help="no progress bar while the video renders")
    q.add_argument("--overwrite", action="store_true", help="replace the --png / --video file if it exists")
    q.set_defaults(func=run_inspect)


def replay_config(args) -> ReplayConfig:
    """The run's ReplayConfig: the --config file's fields (strictly loaded), then the options given."""
    base = None
    if args.config:
        path = Path(args.config)
        if not path.is_file():
            raise UserError(f"{path}: config file not found" if not path.exists() else f"{path}: is not a file")
        try:
            doc = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise UserError(f"{path}: not JSON: {exc}") from None
        if isinstance(doc, dict):
            doc = {**doc, "traj": str(args.traj), "out": str(args.out)}
        try:
            base = load_config(ReplayConfig, doc, str(path))
        except ValueError as exc:
            raise UserError(str(exc)) from None
    cameras = {"cameras": [c for text in args.camera for c in _camera_arg(text)]} if args.camera else {}
    try:
        return config_from_arguments(ReplayConfig, args, OPTIONS, base=base, **cameras)
    except ValueError as exc:
        raise UserError(str(exc)) from None


def run_replay(args) -> int:
    from fbi_data.output import check_writable_folder

    if not Path(args.traj).exists():
        raise UserError(f"{args.traj}: trajectory file not found")
    if Path(args.traj).is_dir():
        raise UserError(f"{args.traj}: is a directory; --traj takes an fbi-rl .h5 file")
    check_writable_folder(args.out)
    cfg = replay_config(args)
    from fbi_data.warp_setup import init_warp

    init_warp(quiet=not cfg.progress)  # Warp prints a line per kernel module it loads; the progress bar says enough
    from fbi_data.replay import ReplayError, replay

    try:
        summary = replay(cfg)
    except ReplayError as exc:
        raise UserError(str(exc)) from None
    print(summary.format())
    return 0


def run_inspect(args) -> int:
    from fbi_data.dataset import open_dataset
    from fbi_data.dataset.format import DatasetError
    from fbi_data.inspect import format_summary
    from fbi_data.output import check_output_file
    from fbi_data.pictures.frame import draw_frame

    if args.png:
        check_output_file(args.png if Path(args.png).suffix else args.png + ".png", args.overwrite)
    if args.video:
        check_output_file(args.video, args.overwrite)
    try:
        print(format_summary(args.dataset))
        problems = open_dataset(args.dataset).cheap_problems()
        if problems:
            raise UserError(f"{args.dataset}: {problems[0]}; run fbi-data verify {args.dataset} for every problem")
        if args.png:
            path, frame = draw_frame(args.dataset, args.episode, args.frame, args.png, overwrite=args.overwrite)
            print(f"wrote {path} (episode {args.episode}, frame {frame})")
        if args.video:
            from fbi_data.pictures.video import render_video

            path, frames = render_video(args.dataset, args.episode, args.video, progress=not args.quiet,
                                        overwrite=args.overwrite)
            print(f"wrote {path} (episode {args.episode}, {frames} frames)")
    except DatasetError as exc:
        raise UserError(str(exc)) from None
    return 0
