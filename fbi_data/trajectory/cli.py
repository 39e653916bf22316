"""``fbi-data validate FILE``."""

from __future__ import annotations

import sys


def register(sub) -> None:
    p = sub.add_parser(
        "validate",
        help="check an fbi-rl trajectory file and print a summary",
        description="Check an fbi-rl HDF5 trajectory file: format and version, required and optional fields "
        "and their shapes, NaN/inf, quaternion norms, joint names against the hand model, objects against "
        "the registry. Prints a summary, or every problem with its episode and field (exit status 1).",
    )
    p.add_argument("file", help="path to an fbi-rl .h5 file")
    p.add_argument("--no-model-check", action="store_true", help="skip loading the hand model and model_xml")
    p.set_defaults(func=run)


def run(args) -> int:
    from fbi_data.trajectory.validate import validate_file

    report = validate_file(args.file, check_model=not args.no_model_check)
    print(report.format(), file=sys.stdout if report.ok else sys.stderr)
    return 0 if report.ok else 1
