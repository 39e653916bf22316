"""``fbi-data`` command line: a thin layer over the Python API.

Each subcommand lives with its stage and registers itself through a
``register(subparsers)`` function; errors the user can fix end in one line on
stderr and exit status 2 (usage) or 1 (bad input), never a traceback.
"""

from __future__ import annotations

import argparse
import sys

from fbi_data import __version__


class UserError(Exception):
    """An error caused by the user's input; printed as one line."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one clear line instead of usage + traceback
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    from fbi_data.commands import register_all

    parser = _Parser(
        prog="fbi-data",
        description="Replay dexterous-hand trajectories into dense tactile datasets "
        "(MuJoCo + Warp contact + point clouds with flow + Zarr).",
    )
    parser.add_argument("--version", action="version", version=f"fbi-data {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    register_all(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"fbi-data {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except (FileNotFoundError, KeyError, ValueError) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"fbi-data {args.command}: error: {msg}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"fbi-data {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    # Re-import so that exception classes are those of fbi_data.cli, not of __main__.
    from fbi_data.cli import main as _main

    sys.exit(_main())
