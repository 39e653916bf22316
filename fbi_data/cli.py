"""``fbi-data`` command line: a thin layer over the Python API.

Each subcommand lives with its stage and registers itself through a
``register(subparsers)`` function; errors the user can fix end in one line on
stderr, never a traceback. Exit status (the same for ``fbi-learn``): 0 done, 1 bad input or
a failed check, 2 bad arguments, 130 interrupted (Ctrl-C), 141 output pipe closed (``| head``).
"""

from __future__ import annotations

import argparse
import os
import sys

from fbi_data import __version__


class UserError(Exception):
    """An error caused by the user's input; printed as one line."""


def _int_at_least(text: str, low: int) -> int:
    """``text`` as an integer >= ``low``, else an argparse error naming the value."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid int value: {text!r}") from None
    if value < low:
        raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
    return value


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1 (the message names the option, before any heavy import)."""
    return _int_at_least(text, 1)


def nonnegative_int(text: str) -> int:
    """argparse type: an integer >= 0."""
    return _int_at_least(text, 0)


def direction(text: str) -> tuple[float, float, float]:
    """argparse type: a direction ``x,y,z`` (three numbers, not all zero)."""
    try:
        value = tuple(float(x) for x in text.split(","))
    except ValueError:
        value = ()
    if len(value) != 3 or not any(value):
        raise argparse.ArgumentTypeError(f"give three numbers x,y,z, not all zero, got {text!r}")
    return value


def device_name(text: str) -> str:
    """argparse type: ``cpu``, ``cuda`` or ``cuda:N``."""
    kind, _, index = text.partition(":")
    if kind == "cpu" and not index or kind == "cuda" and (not index or index.isdigit()):
        return text
    raise argparse.ArgumentTypeError(f"expected cpu, cuda or cuda:N, got {text!r}")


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


def os_error_line(exc: OSError) -> str:
    """``path: reason`` of an OSError (``[Errno 13] ...: 'x'`` reads worse)."""
    if exc.filename is not None:
        return f"{exc.filename}: {exc.strerror or exc}"
    return exc.strerror or str(exc)


def closed_pipe() -> int:
    """The reader of stdout went away (``| head``): stop quietly, as a program killed by SIGPIPE."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())  # the interpreter's last flush at exit must not fail again
    return 141


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code = int(args.func(args) or 0)
        sys.stdout.flush()
        return code
    except BrokenPipeError:
        return closed_pipe()
    except UserError as exc:
        print(f"fbi-data {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:  # a read-only folder, a directory where a file is expected, a full disk
        print(f"fbi-data {args.command}: error: {os_error_line(exc)}", file=sys.stderr)
        return 1
    except (KeyError, ValueError) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"fbi-data {args.command}: error: {msg}", file=sys.stderr)
        return 1
    except MemoryError:
        print(f"fbi-data {args.command}: error: out of memory; ask for less at once (fewer --points, a smaller "
              "camera, fewer --batch-frames or --workers)", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"fbi-data {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    # Re-import so that exception classes are those of fbi_data.cli, not of __main__.
    from fbi_data.cli import main as _main

    sys.exit(_main())
