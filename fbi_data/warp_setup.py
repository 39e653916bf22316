"""Warp initialised without noise on stderr: no banner, no line per kernel module, and not the native
"Warp CUDA warning: Could not find or load the NVIDIA CUDA driver" (printed by Warp's C code straight
to file descriptor 2, once per process, on every machine without a GPU): a CPU run need not act on
it and a CUDA run on such a machine is refused with its own line (``--device``)."""

from __future__ import annotations

import os
import sys
import tempfile

#: native init lines that tell a user nothing to act on
_DROPPED = ("Could not find or load the NVIDIA CUDA driver",)


def _initialised() -> bool:
    from warp._src import context

    return context.runtime is not None


def init_warp(quiet: bool = False) -> None:
    """``wp.init()`` with its native stderr filtered (``quiet``: all of it dropped)."""
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    wp.config.quiet = True
    if _initialised():  # the native lines are printed once per process, at the first init
        return
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as captured:
        os.dup2(captured.fileno(), 2)
        try:
            wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        captured.seek(0)
        lines = captured.read().decode(errors="replace").splitlines(keepends=True)
    kept = [line for line in lines if not any(d in line for d in _DROPPED)]
    if kept and not quiet:
        sys.stderr.write("".join(kept))
