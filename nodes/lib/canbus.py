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

import contextlib
import threading
import time

import can

DEFAULT_BITRATE = 500_000


def _remote_bus_class():
    from can_remote.client import RemoteBus as _Upstream

    class RemoteBus(_Upstream):
        """``can_remote.RemoteBus`` with client-side periodic sends and a send lock.

        With ``preserve_timestamps`` the hub keeps the timestamp this client gives a frame
        (its send time, or the time set by ``stamped``) instead of the hub's own.
        """

        def __init__(self, channel, **config):
            self._send_lock = threading.Lock()
            self._stamp = threading.local()
            self.stamps_frames = bool(config.get("preserve_timestamps"))
            super().__init__(channel, **config)

        def send(self, msg, timeout=None):
            if self.stamps_frames:
                msg.timestamp = getattr(self._stamp, "t", None) or time.time()
            with self._send_lock:
                super().send(msg, timeout)

        _send_periodic_internal = can.BusABC._send_periodic_internal

    return RemoteBus


@contextlib.contextmanager
def stamped(bus, t: float):
    """Frames this thread sends inside the block carry timestamp ``t`` (a bus that keeps
    its clients' timestamps; elsewhere a no-op): a simulated drive stamps the TPDOs answering
    a SYNC with the SYNC's instant, the moment they describe."""
    local = getattr(bus, "_stamp", None)
    if local is None:
        yield
        return
    local.t = t
    try:
        yield
    finally:
        local.t = None


def open_bus(
    interface: str, channel: str, bitrate: int = DEFAULT_BITRATE, *, stamp_frames: bool = False
) -> can.BusABC:
    """A python-can bus; ``interface="remote"`` gets the periodic-send workaround.

    ``stamp_frames`` (remote only): frames sent carry this client's send time (or the one set
    by ``stamped``) through the hub, for simulated hardware whose frames must show when the
    hardware would have sent them. Raises ``ConnectionError`` naming the interface and channel
    when the bus cannot be opened.
    """
    if not interface or not channel:
        raise ValueError(f"CAN interface and channel are required, got {interface!r}, {channel!r}")
    cannot_open: tuple[type[Exception], ...] = (OSError, ValueError, can.CanError)
    try:
        if interface == "remote":
            import http.client

            from can_remote.websocket import WebsocketClosed

            # the remote client's websocket handshake: HTTP errors, asserts on the answer
            # (a server that is not a CAN hub), the hub closing on it
            cannot_open += (http.client.HTTPException, AssertionError, WebsocketClosed)
            config = {"preserve_timestamps": True} if stamp_frames else {}
            return _remote_bus_class()(channel, bitrate=bitrate, **config)
        return can.Bus(interface=interface, channel=channel, bitrate=bitrate)
    except cannot_open as e:
        raise ConnectionError(
            f"cannot open CAN bus interface={interface!r} channel={channel!r}: "
            f"{type(e).__name__}: {e}"
        ) from None


class RxGate:
    """Tells whether frames the bus delivered are still unread by the canopen network.

    ``pending()`` is True while the bus socket holds unread data or a frame taken from it is
    still being dispatched to the network's callbacks. A watchdog asks it before calling a
    heartbeat lost: when the master itself got the CPU late, the heartbeat may be waiting
    in its own socket (the master's lateness, not the drive's silence).
    """

    def __init__(self, network):
        import can as _can

        self.bus = network.bus
        self.in_flight = 0
        self._fd = None
        try:
            self._fd = self.bus.fileno()
        except (NotImplementedError, AttributeError, OSError):
            pass
        recv = self.bus.recv

        def counted_recv(timeout=None):
            msg = recv(timeout)
            if msg is not None:
                self.in_flight += 1
            return msg

        self.bus.recv = counted_recv  # the notifier looks it up at every call

        gate = self

        class _Done(_can.Listener):
            def on_message_received(self, msg):
                gate.in_flight = max(0, gate.in_flight - 1)

        network.notifier.add_listener(_Done())

    def pending(self) -> bool:
        if self.in_flight > 0:
            return True
        if self._fd is None or self._fd < 0:
            return False
        import select

        try:
            return bool(select.select([self._fd], [], [], 0)[0])
        except (OSError, ValueError):
            return False


def start_hub(port: int, host: str = "127.0.0.1"):
    """Start a python-can-remote hub process on ``host:port`` (tests, benchmarks).

    Returns the ``subprocess.Popen``; the hub is ready once ``wait_tcp`` succeeds.
    """
    import subprocess
    import sys

    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "can_remote",
            "-H",
            host,
            "-p",
            str(port),
            "-i",
            "virtual",
            "-c",
            "0",
            "-v",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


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
                raise TimeoutError(
                    f"nothing listening on {host}:{port} after {timeout} s"
                ) from None
            time.sleep(0.05)
