"""``fbi-data layout list | show | validate | render | generate | auto | edit``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from fbi_data.cli import direction
from fbi_data.config import add_config_arguments, config_from_arguments
from fbi_data.layouts.config import AutoLayoutConfig
from fbi_data.serve_config import ServeConfig


def register(subparsers) -> None:
    p = subparsers.add_parser("layout", help="contact-keypoint layouts: list, show, validate, render, generate, auto, edit")
    sub = p.add_subparsers(dest="layout_command", metavar="ACTION", parser_class=type(p))
    sub.required = True

    s = sub.add_parser("list", help="layouts shipped in keypoint_layouts/")
    s.set_defaults(func=cmd_list)

    s = sub.add_parser("show", help="counts per link and region, spacing statistics")
    s.add_argument("name", help="layout name or file")
    s.set_defaults(func=cmd_show)

    s = sub.add_parser("validate", help="schema, on-surface error, spacing, duplicate ids; exit 1 on errors")
    s.add_argument("file", help="layout file (or shipped name)")
    s.set_defaults(func=cmd_validate)

    s = sub.add_parser("render", help="PNG of the hand in an open pose with keypoints coloured by region")
    s.add_argument("name", help="layout name or file")
    s.add_argument("--png", required=True, help="output PNG path")
    s.add_argument("--curl", type=float, help="fraction of each flexion range (default: the hand's readable pose, "
                   "fbi_data.hands.base.READABLE_CURL)")
    s.set_defaults(func=cmd_render)

    s = sub.add_parser("generate", help="build layout file(s) from spec(s)")
    s.add_argument("spec", nargs="+", help="spec file(s) *.spec.json")
    s.add_argument("-o", "--out", help="output file (one spec only; default keypoint_layouts/<name>.json)")
    s.add_argument("--overwrite", action="store_true", help="replace existing layout files")
    s.set_defaults(func=cmd_generate)

    s = sub.add_parser("auto", help="dense layout for any MJCF/URDF hand: grids over each link's collision surface",
                       description="A dense layout for any MJCF / URDF hand: grids of about --pitch spacing cast onto "
                       "each link's collision surface from its six sides (the contact-facing side first: palm normal for "
                       "the palm, towards a point above the palm for the others; --sides contact: that side only), "
                       "validated like the shipped layouts.")
    s.add_argument("--hand", required=True, help="hand registry name or MJCF / URDF file")
    add_config_arguments(s, AutoLayoutConfig, ["pitch", "sides"])
    s.add_argument("--out", required=True, help="output layout file (.json)")
    s.add_argument("--links", help="comma-separated links to cover (default: the palm and every link below it)")
    s.add_argument("--palm-normal", type=direction, help="x,y,z world direction out of the palm at the open pose, "
                   "e.g. 0,0,1 (default: from the geometry: the side the fingers flex towards, or where they stand)")
    s.add_argument("--name", help="layout name (default auto_<pitch>mm)")
    s.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    s.set_defaults(func=cmd_auto)

    s = sub.add_parser("edit", help="browser editor (viser): pose the hand, edit grids, click to add/remove, save")
    s.add_argument("name", help="layout name or file")
    add_config_arguments(s, ServeConfig, ["port", "host"])
    s.add_argument("--out", help="save to this file instead of the layout's own file")
    s.add_argument("--overwrite", action="store_true", help="let Save replace an existing --out file")
    s.set_defaults(func=cmd_edit)


def _load(name: str):
    from fbi_data.cli import UserError
    from fbi_data.layouts.format import load_layout

    try:
        return load_layout(name)
    except (KeyError, FileNotFoundError, ValueError) as exc:
        raise UserError(exc.args[0] if exc.args else str(exc)) from None


def cmd_list(args) -> int:
    from fbi_data.layouts.format import list_layouts, load_layout

    print(f"{'name':<22} {'hand':<9} {'keypoints':>9} {'links':>5} {'regions':>7}  hash")
    for name in list_layouts():
        L = load_layout(name, check_hash=False)
        print(f"{name:<22} {L.hand:<9} {L.num_keypoints:>9} {len(L.link_names):>5} {len(np.unique(L.kp_region)):>7}  {L.hash[:16]}")
    return 0


def cmd_show(args) -> int:
    from fbi_data.layouts.validate import spacing

    L = _load(args.name)
    nn = spacing(L)
    fin = nn[np.isfinite(nn)]
    print(f"layout {L.name}  hand {L.hand}  {L.num_keypoints} keypoints  hash {L.hash}")
    print(f"file {L.path}")
    print(f"total taxel area {L.kp_area.sum() * 1e4:.1f} cm^2; min_spacing {L.min_spacing * 1e3:.2f} mm")
    if len(fin):
        print(f"nearest-neighbour spacing (same link): min {fin.min() * 1e3:.2f}  median {np.median(fin) * 1e3:.2f}  max {fin.max() * 1e3:.2f} mm")
    print("\nper link:")
    for i, n in enumerate(L.link_names):
        sel = L.kp_link == i
        print(f"  {n:<24} {int(sel.sum()):>4}")
    print("\nper region:")
    for r in np.unique(L.kp_region):
        sel = L.kp_region == r
        print(f"  {int(r):>2} {L.region_name(int(r)):<20} {int(sel.sum()):>4}")
    return 0


def cmd_validate(args) -> int:
    from fbi_data.layouts.format import resolve_layout_path
    from fbi_data.layouts.validate import validate_file

    try:
        path = resolve_layout_path(args.file)
    except (KeyError, FileNotFoundError):  # validate_file reports the missing file
        path = Path(args.file)
    layout, rep = validate_file(path)
    if rep.errors:
        for e in rep.errors:
            print(f"error: {e}", file=sys.stderr)
        print(f"{path}: INVALID ({len(rep.errors)} error(s))", file=sys.stderr)
        return 1
    fin = rep.nn_spacing[np.isfinite(rep.nn_spacing)]
    print(f"{path}: ok, {layout.num_keypoints} keypoints, max on-surface error {rep.max_surface_error * 1e3:.4f} mm, "
          f"min spacing {fin.min() * 1e3:.2f} mm (stated {layout.min_spacing * 1e3:.2f} mm), hash {layout.hash[:16]}")
    return 0


def cmd_render(args) -> int:
    from fbi_data.hands import get_hand
    from fbi_data.layouts.render import render_layout

    L = _load(args.name)
    hand = get_hand(L.hand)
    out = render_layout(L, args.png, hand=hand, q=hand.readable_pose() if args.curl is None else hand.readable_pose(args.curl))
    print(f"wrote {out}")
    return 0


def cmd_generate(args) -> int:
    from fbi_data.layouts.generate import main

    argv = list(args.spec) + (["-o", args.out] if args.out else []) + (["--overwrite"] if args.overwrite else [])
    return main(argv)


def cmd_auto(args) -> int:
    from fbi_data.cli import UserError
    from fbi_data.output import check_output_file

    out = Path(args.out)
    if out.suffix != ".json":
        raise UserError(f"--out {out}: a layout file ends in .json")
    check_output_file(out, args.overwrite)  # before the layout is built
    auto = config_from_arguments(AutoLayoutConfig, args, ["pitch", "sides"])
    pitch = auto.pitch
    if not pitch > 0:
        raise UserError(f"--pitch {pitch}: must be a positive length in m")
    normal = args.palm_normal
    from fbi_data.layouts.auto import auto_layout
    from fbi_data.layouts.validate import validate_layout

    links = [n.strip() for n in args.links.split(",") if n.strip()] if args.links else None
    try:
        layout = auto_layout(args.hand, pitch, links, normal, args.name, sides=auto.sides)
    except (FileNotFoundError, ValueError) as exc:
        raise UserError(str(exc)) from None
    rep = validate_layout(layout)
    if not rep.ok:
        raise UserError(f"the automatic layout on {args.hand} does not validate: {rep.errors[0]}")
    layout.save(out)
    print(f"wrote {out}: {layout.num_keypoints} keypoints on {len(layout.link_names)} links, max on-surface error "
          f"{rep.max_surface_error * 1e3:.4f} mm, hash {layout.hash[:16]}")
    return 0


def cmd_edit(args) -> int:
    from fbi_data.layouts.editor import LayoutEditor
    from fbi_data.output import check_output_file

    L = _load(args.name)
    own = Path(L.path).resolve() if L.path else None
    if args.out and Path(args.out).resolve() != own:  # editing a layout saves onto its own file
        check_output_file(args.out, args.overwrite)  # before the server starts, not at the first Save
    serve = config_from_arguments(ServeConfig, args, ["host", "port"])
    editor = LayoutEditor(L, host=serve.host, port=serve.port, save_path=Path(args.out) if args.out else None)
    print(f"layout editor for {L.name} at http://{serve.host}:{editor.port}  (Ctrl-C to stop)")
    editor.serve_forever()
    return 0


if __name__ == "__main__":  # pragma: no cover
    parser = argparse.ArgumentParser(prog="fbi-data")
    register(parser.add_subparsers(dest="command"))
    a = parser.parse_args()
    sys.exit(a.func(a))
