"""Where the browser pages (``fbi-data view``, ``fbi-data layout edit``) are served; defaults once."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ServeConfig:
    """The address of a viser page."""

    host: str = "127.0.0.1"
    """Address to serve on (127.0.0.1: this machine only)."""
    port: int = 8080
    """HTTP port to serve on (0: any free port)."""

    def __post_init__(self):
        if isinstance(self.port, bool) or not isinstance(self.port, int) or not 0 <= self.port <= 65535:
            raise ValueError(f"ServeConfig.port {self.port!r}: a TCP port is an integer in 0..65535 (0: any free port)")
        if not isinstance(self.host, str) or not self.host.strip():
            raise ValueError(f"ServeConfig.host {self.host!r}: give an address to serve on, such as 127.0.0.1")
