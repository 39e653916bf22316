"""``fbi-data view``: the browser viewer of a stored dataset."""

from __future__ import annotations

from fbi_data.cli import UserError
from fbi_data.config import add_config_arguments, config_from_arguments
from fbi_data.serve_config import ServeConfig


def register(sub) -> None:
    p = sub.add_parser(
        "view",
        help="browser viewer (viser): play stored episodes back with hand, object, points, flow and tactile",
        description="Serve a page on localhost that plays a replay dataset back: the posed hand and object meshes, "
        "the camera's point cloud with its ground-truth flow, the goal cloud and the keypoints coloured by contact "
        "force; beside them, tied to the frame, per-link contact count and force, joint positions and actions over "
        "the episode, the per-link tactile map and the cloud seen from the replay camera. Each browser tab has its "
        "own frame and camera; arrow keys step frames. The store is opened read-only; one still being written "
        "shows its committed episodes ('reload store' picks up new ones). Only pages of this server may connect.",
    )
    p.add_argument("dataset", help="Zarr store written by fbi-data replay")
    p.add_argument("--episode", type=int, default=0, help="episode shown first (default 0)")
    add_config_arguments(p, ServeConfig, ["host", "port"])
    p.set_defaults(func=run_view)


def run_view(args) -> int:
    from fbi_data.dataset.format import DatasetError
    from fbi_data.viewer.app import StoreViewer

    try:
        serve = config_from_arguments(ServeConfig, args, ["host", "port"])
        viewer = StoreViewer(args.dataset, episode=args.episode, host=serve.host, port=serve.port)
    except (DatasetError, IndexError) as exc:
        raise UserError(str(exc)) from None
    print(f"viewer of {args.dataset} at http://{serve.host}:{viewer.port}  (Ctrl-C to stop)")
    viewer.serve_forever()
    return 0
