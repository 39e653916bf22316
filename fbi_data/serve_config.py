"""Where the browser pages (``fbi-data view``, ``fbi-data layout edit``) are served; defaults once."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ServeConfig:
    """The address of a viser page."""

    host: str = "127.0.0.1"
    """Address to serve on (127.0.0.1: this machine only)."""
    port: int = 8080
    """HTTP port to serve on."""
