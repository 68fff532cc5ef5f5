"""Opening a CAN bus that is not there: a ConnectionError naming the interface and channel."""

import http.server
import socket
import threading

import pytest

from nodes.lib.canbus import open_bus


@pytest.fixture
def web_server():
    """A real HTTP server that is not a CAN hub (it answers the websocket upgrade with 501)."""
    srv = http.server.HTTPServer(("127.0.0.1", 0), http.server.BaseHTTPRequestHandler)
    t = threading.Thread(target=srv.serve_forever, args=(0.05,), daemon=True)
    t.start()
    yield f"ws://127.0.0.1:{srv.server_address[1]}/"
    srv.shutdown()
    srv.server_close()


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_bus_that_cannot_be_opened_is_named(web_server):
    cases = [
        ("remote", f"ws://127.0.0.1:{_closed_port()}/", "ConnectionRefusedError"),
        ("remote", web_server, "AssertionError"),  # not a hub: can_remote's handshake asserts
        ("remote", "ws://127.0.0.1:port/", "InvalidURL"),
        ("no-such-interface", "can0", "CanInterfaceNotImplementedError"),
    ]
    for interface, channel, cause in cases:
        with pytest.raises(ConnectionError) as e:
            open_bus(interface, channel)
        assert f"interface={interface!r} channel={channel!r}: {cause}" in str(e.value)
