"""``fbi-data verify STORE``."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser(
        "verify",
        help="read every chunk of a dataset and check it; exit 1 on any problem",
        description="Read every chunk of a Zarr store written by fbi-data replay and check shapes, lengths, "
        "episode_ends, dtypes, finiteness of every array and the provenance attributes. Prints one line per "
        "problem naming the array and chunk (exit status 1), or one line saying the store is sound.",
    )
    p.add_argument("dataset", help="Zarr store written by fbi-data replay")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run_verify)


def run_verify(args) -> int:
    import sys

    from fbi_data.dataset.verify import verify_store

    report = verify_store(args.dataset, progress=not args.quiet and sys.stderr.isatty())
    print(report.format(), file=sys.stdout if report.ok else sys.stderr)
    return 0 if report.ok else 1
