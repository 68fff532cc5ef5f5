"""Opening the CAN bus: python-can with the interface and channel from the launch file.

On this machine the bus is a ``python-can-remote`` hub (``interface="remote"``,
``channel="ws://127.0.0.1:PORT/"``); on the testbed it is ``socketcan``/``can0``.

python-can-remote 0.3.0's ``CyclicSendTask.modify_data`` calls ``super(self)`` and raises,
so any periodic frame whose data changes (a LocalNode's heartbeat at its first NMT change,
a TPDO started with ``start()``) silently stops after its first change. Instead of forking
the library, ``RemoteBus`` below uses python-can's own thread-based cyclic sender (whose
``modify_data`` works) rather than the hub-side one, and serialises sends because that
thread and the caller's thread share one websocket.
"""
from __future__ import annotations

import threading

import can

DEFAULT_BITRATE = 500_000


def _remote_bus_class():
    from can_remote.client import RemoteBus as _Upstream

    class RemoteBus(_Upstream):
        """``can_remote.RemoteBus`` with client-side periodic sends and a send lock."""

        def __init__(self, channel, **config):
            self._send_lock = threading.Lock()
            super().__init__(channel, **config)

        def send(self, msg, timeout=None):
            with self._send_lock:
                super().send(msg, timeout)

        _send_periodic_internal = can.BusABC._send_periodic_internal

    return RemoteBus


def open_bus(interface: str, channel: str, bitrate: int = DEFAULT_BITRATE) -> can.BusABC:
    """A python-can bus; ``interface="remote"`` gets the periodic-send workaround.

    Raises ``ConnectionError`` naming the interface and channel when the bus cannot be opened.
    """
    if not interface or not channel:
        raise ValueError(f"CAN interface and channel are required, got {interface!r}, {channel!r}")
    try:
        if interface == "remote":
            return _remote_bus_class()(channel, bitrate=bitrate)
        return can.Bus(interface=interface, channel=channel, bitrate=bitrate)
    except (OSError, can.CanError, Exception) as e:  # the remote client raises bare socket errors
        raise ConnectionError(f"cannot open CAN bus interface={interface!r} channel={channel!r}: "
                              f"{type(e).__name__}: {e}") from None


def start_hub(port: int, host: str = "127.0.0.1"):
    """Start a python-can-remote hub process on ``host:port`` (tests, benchmarks).

    Returns the ``subprocess.Popen``; the hub is ready once ``wait_tcp`` succeeds.
    """
    import subprocess
    import sys
    return subprocess.Popen([sys.executable, "-m", "can_remote", "-H", host, "-p", str(port),
                             "-i", "virtual", "-c", "0", "-v"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)


def wait_tcp(port: int, host: str = "127.0.0.1", timeout: float = 10.0) -> None:
    """Block until a TCP connect to ``host:port`` succeeds; ``TimeoutError`` otherwise."""
    import socket
    import time
    end = time.monotonic() + timeout
    while True:
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return
        except OSError:
            if time.monotonic() > end:
                raise TimeoutError(f"nothing listening on {host}:{port} after {timeout} s") from None
            time.sleep(0.05)
