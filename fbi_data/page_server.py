"""The viser server behind ``fbi-data view`` and ``fbi-data layout edit``: a checked address, a websocket that
only this server's own page may open, and (for the viewer) arrow keys that step frames.

A browser sends the page's origin with every websocket handshake, and a script on another site can open a
websocket to localhost like any page can. So a connection whose ``Origin`` is not this server's address
(the ``Host`` it was reached at, and that host a loopback name, an IP address, this machine's name or the
``--host`` given: a name that an attacker's DNS points here does not count) is closed before anything is
sent to it: it sees no scene and can press no button. A client that sends no ``Origin`` is not a browser
page and may connect.
"""

from __future__ import annotations

import ipaddress
import socket
import tempfile
import threading
import time
from pathlib import Path
from urllib.parse import urlsplit

from fbi_data.serve_config import ServeConfig

#: close code of a refused websocket (RFC 6455: policy violation)
REFUSED = 1008
_LOOPBACK = {"localhost", "localhost.localdomain", "ip6-localhost"}

#: the viewer's keys: arrows never reach viser's camera controls (which listen on ``document``, above
#: ``body``); ArrowLeft / ArrowRight outside a text field or slider press the frame-step buttons
FRAME_KEYS_SCRIPT = """<script>
document.body.addEventListener("keydown", (e) => {
  if (!e.code.startsWith("Arrow")) return;
  e.stopPropagation();
  const t = e.target, tag = t && t.tagName;
  if (tag === "INPUT" || tag === "TEXTAREA" || tag === "SELECT" || (t && t.isContentEditable)) return;
  if (t && t.getAttribute && t.getAttribute("role") === "slider") return;  /* the slider steps itself */
  const label = {ArrowRight: "%(next)s", ArrowLeft: "%(previous)s"}[e.code];
  const button = label && [...document.querySelectorAll("button")].find((b) => b.textContent.trim() === label);
  if (button) { button.click(); e.preventDefault(); }
});
</script>"""
NEXT_FRAME, PREVIOUS_FRAME = "frame \u25b6", "\u25c0 frame"

_construct = threading.Lock()  # the client page is chosen while a server is built
_pages: dict[str, Path] = {}
_page_dirs: list[tempfile.TemporaryDirectory] = []


def origin_allowed(origin: str | None, host_header: str | None, serve_host: str) -> bool:
    """Whether a websocket handshake with ``Origin: origin`` that reached this server as ``Host: host_header``
    comes from this server's own page."""
    if origin is None:
        return True
    parts = urlsplit(origin)
    if parts.scheme not in ("http", "https") or not host_header or parts.netloc.lower() != host_header.lower():
        return False
    name = (parts.hostname or "").lower()
    if name in _LOOPBACK or name == serve_host.lower():
        return True
    try:
        ipaddress.ip_address(name)
        return True
    except ValueError:
        pass
    return name in {socket.gethostname().lower(), socket.getfqdn().lower()}


def start_server(host: str = ServeConfig.host, port: int = ServeConfig.port, frame_keys: bool = False):
    """A started ``viser.ViserServer`` on ``host:port`` (checked: ValueError naming the field) that refuses
    websockets from other origins; ``frame_keys``: serve the page with ``FRAME_KEYS_SCRIPT``."""
    import viser
    import viser.infra

    ServeConfig(host=host, port=port)
    original = viser.infra.WebsockServer
    page = _page(FRAME_KEYS_SCRIPT % {"next": NEXT_FRAME, "previous": PREVIOUS_FRAME}) if frame_keys else None

    class _Served(original):
        def __init__(self, *args, **kwargs):
            if page is not None:
                kwargs["http_server_root"] = page
            super().__init__(*args, **kwargs)
            self._client_connect_cb.insert(0, _origin_guard(self, host))  # before viser streams anything

    with _construct:  # viser builds its websocket server inside its constructor
        viser.infra.WebsockServer = _Served
        try:
            return viser.ViserServer(host=host, port=port, verbose=False)
        finally:
            viser.infra.WebsockServer = original


def serve_until_interrupted(stop) -> None:
    """Block until Ctrl-C, then call ``stop()`` (the commands' main loop)."""
    try:
        while True:
            time.sleep(1.0)
    finally:
        stop()


def _origin_guard(websock_server, serve_host: str):
    async def guard(connection) -> None:
        live = websock_server._live_connections.get(connection.client_id)
        if live is None:
            return
        origin, host = (live.request.headers.get_all(name) for name in ("Origin", "Host"))
        if len(origin) > 1 or len(host) != 1 or not origin_allowed(origin[0] if origin else None, host[0], serve_host):
            await live.close(REFUSED, "origin not allowed")
    return guard


def _page(script: str) -> Path:
    """A folder holding viser's client page with ``script`` added before ``</body>`` (made once a process)."""
    import viser

    if script not in _pages:
        source = Path(viser.__file__).resolve().parent / "client" / "build" / "index.html"
        html = source.read_text(encoding="utf-8")
        folder = tempfile.TemporaryDirectory(prefix="fbi-viewer-page-")
        _page_dirs.append(folder)
        head, sep, tail = html.rpartition("</body>")
        (Path(folder.name) / "index.html").write_text(head + script + sep + tail if sep else html + script,
                                                       encoding="utf-8")
        _pages[script] = Path(folder.name)
    return _pages[script]
