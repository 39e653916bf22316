"""``fbi-data replay`` and ``fbi-data inspect``."""

from __future__ import annotations

import json
from pathlib import Path

from fbi_data.cli import UserError, device_name, positive_int


def _camera_arg(text: str):
    """``--camera`` value: a JSON object of CameraConfig fields, or a path to a JSON file holding one or a list."""
    from fbi_data.config import load_config
    from fbi_data.vision import CameraConfig

    try:
        doc = json.loads(Path(text).read_text()) if Path(text).is_file() else json.loads(text)
    except json.JSONDecodeError as exc:
        raise UserError(f"--camera: not JSON or a JSON file: {exc}") from None
    docs = doc if isinstance(doc, list) else [doc]
    try:
        return [load_config(CameraConfig, d, "--camera") for d in docs]
    except ValueError as exc:
        raise UserError(str(exc)) from None


def register(sub) -> None:
    p = sub.add_parser(
        "replay",
        help="replay an fbi-rl file into a Zarr dataset (contact, point clouds, flow)",
        description="Replay trajectories: forward kinematics of the keypoint layout, Warp barrier contact at every "
        "keypoint (dense, link-wise, real-sensor model), partial point clouds from depth camera(s) with "
        "ground-truth flow, goal clouds; writes a DP3-compatible Zarr store episode by episode.",
    )
    p.add_argument("--traj", required=True, help="fbi-rl .h5 trajectory file")
    p.add_argument("--out", required=True, help="output Zarr store (directory)")
    hand = p.add_mutually_exclusive_group()
    hand.add_argument("--hand", help="registry hand overriding the file's 'hand' attribute")
    hand.add_argument("--hand-model", help="MJCF/URDF path of the hand overriding the file's 'hand'")
    p.add_argument("--layout", help="keypoint layout name or JSON file (default: the hand's dense layout, shadow_456)")
    p.add_argument("--sensor-layout", help="real-sensor layout (default for shadow: shadow_sensor_148; 'none' disables)")
    p.add_argument("--camera", action="append", help="camera as JSON (CameraConfig fields) or a JSON file; repeat for several")
    p.add_argument("--points", type=positive_int, default=1024,
                   help="points per cloud after farthest-point sampling (default 1024)")
    p.add_argument("--device", type=device_name, default="cpu", help="cpu, cuda or cuda:N (default cpu)")
    p.add_argument("--workers", type=positive_int, default=1,
                   help="episodes replayed in parallel processes of this host (default 1; --executor process)")
    p.add_argument("--executor", choices=("process", "ray"), default="process",
                   help="where episodes run: 'process' (this host, --workers processes; default) or 'ray' (Ray "
                        "tasks, one CPU each, one GPU each with --device cuda; needs pip install 'fbi-toolkit[ray]')")
    p.add_argument("--ray-address", metavar="ADDRESS",
                   help="Ray cluster to join (host:port of its head, or 'auto'; default: start a local Ray)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--resume", action="store_true", help="continue an interrupted replay into the same store")
    mode.add_argument("--overwrite", action="store_true", help="delete an existing store and start again")
    p.add_argument("--zarr-format", type=int, choices=(2, 3), default=2, help="Zarr format (default 2: zarr 2.x readers)")
    p.add_argument("--contact-geometry", choices=("collision", "visual"), default="collision",
                   help="object surface for contact: its convex collision parts, as MuJoCo simulated them "
                        "(default), or the visual mesh")
    p.add_argument("--write-frames", type=positive_int, default=1000,
                   help="write finished episodes in groups of at least this many frames (default 1000; 1: every "
                        "episode at once; a killed run loses at most one group's work)")
    p.add_argument("--batch-frames", type=positive_int, default=None,
                   help="replay consecutive episodes of one object together, up to this many frames per batch (the "
                        "same store whatever the value; default per device: fbi_data.replay.config.BATCH_FRAMES; "
                        "1: one episode at a time)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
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


def run_replay(args) -> int:
    from fbi_data.output import check_writable_folder

    if not Path(args.traj).exists():
        raise UserError(f"{args.traj}: trajectory file not found")
    if Path(args.traj).is_dir():
        raise UserError(f"{args.traj}: is a directory; --traj takes an fbi-rl .h5 file")
    check_writable_folder(args.out)
    from fbi_data.warp_setup import init_warp

    init_warp(quiet=args.quiet)  # Warp prints a line per kernel module it loads; the progress bar says enough
    from fbi_data.replay import ReplayConfig, ReplayError, replay
    from fbi_data.vision import CameraConfig, VisionConfig
    sensor = "" if (args.sensor_layout or "").lower() == "none" else args.sensor_layout
    try:
        cfg = ReplayConfig(
            traj=args.traj,
            out=args.out,
            hand=args.hand_model or args.hand,
            layout=args.layout,
            sensor_layout=sensor,
            cameras=[c for text in args.camera for c in _camera_arg(text)] if args.camera else [CameraConfig()],
            vision=VisionConfig(num_points=args.points),
            device=args.device,
            workers=args.workers,
            executor=args.executor,
            ray_address=args.ray_address,
            resume=args.resume,
            overwrite=args.overwrite,
            zarr_format=args.zarr_format,
            progress=not args.quiet,
            contact_geometry=args.contact_geometry,
            write_frames=args.write_frames,
            batch_frames=args.batch_frames,
        )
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
