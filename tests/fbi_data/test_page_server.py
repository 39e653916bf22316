"""The viser server of the viewer and the layout editor: real websocket handshakes from another site are closed
before anything is sent, the page's own origin is served; a port outside 0..65535 is one line and exit 1."""

import pytest

from fbi_data.cli import main as cli_main
from fbi_data.page_server import REFUSED, origin_allowed
from fbi_data.viewer.app import StoreViewer


@pytest.fixture
def viewer(small_store, free_port):
    v = StoreViewer(small_store, port=free_port())
    yield v
    v.stop()


def test_a_page_of_another_site_gets_nothing_and_the_own_page_gets_the_scene(viewer, handshake):
    port = viewer.port
    assert handshake(port, "http://evil.example.com") == (0, REFUSED)
    assert handshake(port, f"http://evil.example.com:{port}") == (0, REFUSED)  # same port, other host
    # DNS rebinding: the attacker's name pointed at 127.0.0.1, so Origin and Host agree, on a name not ours
    assert handshake(port, f"http://evil.example.com:{port}", host="evil.example.com") == (0, REFUSED)
    received, code = handshake(port, f"http://127.0.0.1:{port}")
    assert received > 0 and code is None  # the scene and the GUI stream to the viewer's own page
    received, code = handshake(port, f"http://localhost:{port}", host="localhost")
    assert received > 0 and code is None


@pytest.mark.parametrize("origin, host, ok", [
    (None, "127.0.0.1:8080", True),  # not a browser page
    ("http://127.0.0.1:8080", "127.0.0.1:8080", True),
    ("http://[::1]:8080", "[::1]:8080", True),
    ("http://127.0.0.1:8081", "127.0.0.1:8080", False),
    ("https://evil.example.com", "127.0.0.1:8080", False),
    ("http://evil.example.com:8080", "evil.example.com:8080", False),
    ("null", "127.0.0.1:8080", False),  # a sandboxed frame or a file:// page
    ("http://127.0.0.1:8080", None, False),
])
def test_origin_rule(origin, host, ok):
    assert origin_allowed(origin, host, "127.0.0.1") is ok


@pytest.mark.parametrize("command", [["view", "STORE"], ["layout", "edit", "shadow_sensor_148"]])
@pytest.mark.parametrize("port", ["99999", "-1", "65536"])
def test_a_port_out_of_range_is_one_line(command, port, small_store, capsys):
    argv = [str(small_store) if a == "STORE" else a for a in command] + ["--port", port]
    assert cli_main(argv) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"--port {port}" in err and "0..65535" in err


def test_the_python_api_refuses_a_bad_port_before_serving(small_store):
    with pytest.raises(ValueError, match="port 70000"):
        StoreViewer(small_store, port=70000)
