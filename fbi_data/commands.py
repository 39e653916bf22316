"""Registry of ``fbi-data`` subcommands; each stage module contributes ``register``."""

from __future__ import annotations

import importlib

#: module paths whose ``register(subparsers)`` adds a subcommand, in help order
COMMAND_MODULES = (
    "fbi_data.trajectory.cli",  # validate
    "fbi_data.sim.cli",  # rollout
    "fbi_data.replay.cli",  # replay, inspect
    "fbi_data.dataset.cli",  # verify
    "fbi_data.layouts.cli",  # layout
    "fbi_data.viewer.cli",  # view
)


def register_all(subparsers) -> None:
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
