"""The node base: one process, a short loop over events (see nodes/README.md)."""

from __future__ import annotations

import argparse
import atexit
import collections
import ctypes
import json
import logging
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

import zmq

from messages import DecodeError, Message

from . import registry
from .params import ParamError, help_lines, resolve
from .services import ServiceClient, ServiceError, ServiceServer
from .transport import Publisher, Subscriber, TransportError

HEARTBEAT_S = 1.0
PARENT_GONE_GRACE_S = 5.0
FLUSH_S = 60  # at a normal end, how long lossless outputs wait for slow subscribers
_PR_SET_PDEATHSIG = 1


@dataclass
class Event:
    """One thing for the node to handle: ``kind`` is ``"input"`` (``msg`` arrived on input
    ``port`` from ``topic``), ``"timer"`` (``port`` is the timer's name), ``"service"`` (a
    request to a service served without handler: answer with ``ev.reply(body)``) or
    ``"socket"`` (a socket of ``bind_socket`` named ``port`` is readable)."""

    port: str
    kind: str
    _msg: Message | None = None
    topic: str = ""
    _reply: Callable | None = None

    @property
    def msg(self) -> Message:
        """The message of an input event, or the request of a service event."""
        if self._msg is None:
            raise RuntimeError(f"a {self.kind} event carries no message")
        return self._msg

    def reply(self, body: dict | None = None, error: str | None = None) -> None:
        if self._reply is None:
            raise RuntimeError("only service events can be replied to")
        self._reply(body, error)
        self._reply = None


def _pairs(items: list[str] | None, what: str) -> list[tuple[str, str]]:
    out = []
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ParamError(f"{what} {item!r} must be NAME=VALUE")
        out.append((key, value))
    return out


_prctl: Callable[..., int] | None
try:
    # bound once at import: the launcher calls it between fork and exec, where loading a
    # library could deadlock on a lock another thread held at the fork
    _prctl = ctypes.CDLL(None, use_errno=True).prctl
except (OSError, AttributeError):
    _prctl = None


def set_parent_death_signal(sig: int = signal.SIGTERM) -> None:
    """Ask Linux to send ``sig`` to this process when its parent dies (no-op elsewhere)."""
    if _prctl is not None:
        _prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0)


START_FD_ENV = "REGOLAB_START_FD"


def wait_for_turn() -> None:
    """Block until the launcher says it is this node's turn to start.

    The launcher starts every local process at once, so that their imports overlap, and lets
    them go on one after another in the launch file's order (a node's subscribers are up
    before it publishes): one byte on the pipe named by ``$REGOLAB_START_FD``. End of file
    there is a launch stopped (or a launcher gone) before this node's turn: the node exits
    with status 0 without starting, nothing of it to lose. A node started by hand has no such
    pipe and goes on at once.
    """
    fd = os.environ.pop(START_FD_ENV, None)
    if fd is None:
        return
    try:
        go = os.read(int(fd), 1)
    except KeyboardInterrupt:
        raise SystemExit(130) from None
    finally:
        os.close(int(fd))
    if not go:
        print("not started: the launch stopped before this node's turn", file=sys.stderr)
        raise SystemExit(0)


def parse_argv(name: str, spec: Mapping, argv: list[str] | None) -> argparse.Namespace:
    lines = help_lines(spec)
    p = argparse.ArgumentParser(
        prog=f"python -m nodes.{name}",
        description=f"regolab node {name}",
        epilog="parameters:\n" + ("\n".join(lines) or "  none"),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--name", default=name, help="node name (replicas: NAME.i)")
    p.add_argument("--param", "-p", action="append", metavar="K=V", help="set a parameter (text)")
    p.add_argument(
        "--params-json", default="{}", metavar="JSON", help="parameters as a JSON object (typed)"
    )
    p.add_argument(
        "--input",
        "-i",
        action="append",
        metavar="PORT=TOPIC[@ENDPOINT]",
        help="subscribe PORT to TOPIC (its publishers in the run dir, or the one at ENDPOINT, "
        "e.g. a tcp:// publisher on another host)",
    )
    p.add_argument(
        "--server-key",
        action="append",
        metavar="TOPIC=KEY",
        help="CURVE public key of the publisher of TOPIC@ENDPOINT (`regolab topics` shows it)",
    )
    p.add_argument(
        "--output", "-o", action="append", metavar="PORT=TOPIC", help="publish PORT on TOPIC"
    )
    p.add_argument(
        "--policy", action="append", metavar="TOPIC=POLICY", help="lossless | latest | work"
    )
    p.add_argument(
        "--expect",
        action="append",
        metavar="TOPIC=N",
        help="wait for N subscribers before the first message on TOPIC",
    )
    p.add_argument("--bind", action="append", metavar="TOPIC=ENDPOINT", help="e.g. tcp://0.0.0.0:*")
    p.add_argument("--hwm", action="append", metavar="TOPIC=N", help="high-water mark of TOPIC")
    p.add_argument("--keys", default=None, metavar="DIR", help="CURVE keys (regolab keys DIR)")
    p.add_argument("--insecure", action="store_true", help="allow non-loopback tcp without CURVE")
    p.add_argument(
        "--run-dir", default=None, metavar="DIR", help="run directory (default $REGOLAB_RUN_DIR)"
    )
    p.add_argument("--log-level", default=os.environ.get("REGOLAB_LOG_LEVEL", "INFO"))
    return p.parse_args(argv)


class Node:
    """A regolab node: ``Node(name, PARAMS, argv=None)``.

    Command line (what the launcher passes; also for starting a node by hand)::

        python -m nodes.stereo --name stereo --param disparities=96 --params-json '{"k": 1}' \\
            --input pairs=stereo/pairs --output depth=stereo/depth \\
            [--policy stereo/pairs=work] [--expect stereo/depth=1] [--bind T=tcp://0.0.0.0:*] \\
            [--hwm T=4] [--keys DIR] [--insecure] [--run-dir DIR] [--log-level DEBUG]

    ``--params-json`` carries typed values, ``--param`` text values (parsed by type) and
    overrides. An input port may be given several times (several topics). An output port not
    wired on the command line publishes on ``<name>/<port>``. Without ``--run-dir`` the run
    directory is ``$REGOLAB_RUN_DIR`` or ``default`` under the run folders' root
    (``registry.root_dir()``).

    Attributes and methods: ``params``, ``log``, ``run_dir``, ``name``; ``output(port)`` ->
    ``Publisher`` (``.send(type, fields=, arrays=, sim_time=, frame_id=)``); ``ready()``;
    ``events()``; ``timer(name, period_s)``; ``service(name, handler=None)``;
    ``call(service, fields=None, timeout=10)``; ``stop()``.

    SIGINT/SIGTERM end ``events()`` (a second one exits at once). Heartbeats come from a
    background thread, so a node busy in a long computation still shows as alive. The node
    exits by itself when its launcher dies (PR_SET_PDEATHSIG and a parent-pid check).
    """

    def __init__(self, name: str, params: Mapping, argv: list[str] | None = None):
        args = parse_argv(name, params, sys.argv[1:] if argv is None else argv)
        self.name = args.name
        self.base_name = name
        self.started = time.monotonic()
        self.state = "starting"
        self.log = self._make_logger(args.log_level)
        try:
            typed = json.loads(args.params_json)
            if not isinstance(typed, dict):
                raise ParamError("--params-json must be a JSON object")
        except json.JSONDecodeError as e:
            raise ParamError(f"--params-json is not JSON: {e}") from None
        try:
            self.params = resolve(
                params, typed, dict(_pairs(args.param, "--param")), where=self.name
            )
        except ParamError as e:
            if argv is not None:
                raise
            # started as a program: a clear message, no traceback
            print(e, file=sys.stderr)  # it names the node
            raise SystemExit(2) from None
        wait_for_turn()
        try:
            self.run_dir = registry.resolve_run_dir(args.run_dir)
        except registry.RunRootError as e:
            if argv is not None:
                raise
            print(f"{self.name}: {e}", file=sys.stderr)  # started as a program: no traceback
            raise SystemExit(2) from None
        self._inputs: dict[str, list[str]] = {}
        self._endpoints: dict[str, str] = {}  # topic -> endpoint given on the command line
        for port, topic in _pairs(args.input, "--input"):
            topic, at, endpoint = topic.partition("@")
            if at:
                if not endpoint.startswith(("tcp://", "ipc://")):
                    raise ParamError(
                        f"--input {port}={topic}@{endpoint}: "
                        "the endpoint must be tcp://HOST:PORT or ipc://PATH"
                    )
                self._endpoints[topic] = endpoint
            self._inputs.setdefault(port, []).append(topic)
        self._server_keys = dict(_pairs(args.server_key, "--server-key"))
        self._output_topics = dict(_pairs(args.output, "--output"))
        launch = registry.launch_info(self.run_dir).get("topics", {})
        self._policy = {t: c.get("policy") for t, c in launch.items() if isinstance(c, dict)}
        self._policy.update(dict(_pairs(args.policy, "--policy")))
        self._expect = {t: int(n) for t, n in _pairs(args.expect, "--expect")}
        self._bind = dict(_pairs(args.bind, "--bind"))
        self._hwm = {t: int(n) for t, n in _pairs(args.hwm, "--hwm")}
        self._keys = args.keys or os.environ.get("REGOLAB_KEYS") or None
        self._insecure = args.insecure
        self._stop = threading.Event()  # ends events()
        self._abort = threading.Event()  # a signal: also gives up sends blocked on slow subscribers
        self._signalled = 0
        self._outputs: dict[str, Publisher] = {}
        self._subs: list[tuple[str, Subscriber]] = []
        self._servers: dict[str, ServiceServer] = {}
        self._clients: dict[str, ServiceClient] = {}
        self._timers: dict[str, list[float]] = {}
        self._raw: dict[str, zmq.Socket] = {}  # sockets bound by bind_socket()
        self._subs_changed = False
        self._posted: collections.deque[str] = collections.deque()
        self._closed = False
        self._node_file = Path(self.run_dir) / "nodes" / f"{registry.escape(self.name)}.json"
        other = registry.read_json(self._node_file)
        if (
            other
            and other.get("pid") != os.getpid()
            and registry.pid_alive(other.get("pid", -1))
            and other.get("state") not in ("stopped",)
        ):
            raise TransportError(
                f"a node named {self.name!r} is already running (pid {other['pid']}) "
                f"in {self.run_dir}"
            )
        self._watch_parent()
        self._install_signals()
        for port, topics in self._inputs.items():
            for topic in topics:
                self._subs.append(
                    (
                        port,
                        Subscriber(
                            self.run_dir,
                            topic,
                            self._policy.get(topic),
                            node=self.name,
                            keys=self._keys,
                            hwm=self._hwm.get(topic),
                            logger=self.log,
                            endpoint=self._endpoints.get(topic),
                            server_key=self._server_keys.get(topic),
                        ),
                    )
                )
        self._write_heartbeat()
        self._hb = threading.Thread(target=self._heartbeat_loop, name="heartbeat", daemon=True)
        self._hb.start()
        # a node that returns without closing still flushes its lossless outputs
        atexit.register(self.close)

    # -- set-up ------------------------------------------------------------------------------

    def _make_logger(self, level: str) -> logging.Logger:
        log = logging.getLogger(f"regolab.{self.name}")
        root = logging.getLogger()
        if not root.handlers:
            h = logging.StreamHandler(sys.stderr)
            # under the launcher every line is already prefixed with the node name
            fmt = (
                "%(levelname)s %(message)s"
                if os.environ.get("REGOLAB_LAUNCHED")
                else "%(asctime)s [%(name)s] %(levelname)s %(message)s"
            )
            h.setFormatter(logging.Formatter(fmt))
            root.addHandler(h)
        root.setLevel(getattr(logging, str(level).upper(), logging.INFO))
        return log

    def _watch_parent(self) -> None:
        self._parent = None
        want = os.environ.get("REGOLAB_PARENT_PID")
        if want and want.isdigit():
            set_parent_death_signal(signal.SIGTERM)
            self._parent = int(want)
            if os.getppid() != self._parent:  # the launcher died before prctl took effect
                self.log.error("launcher (pid %s) is gone, exiting", want)
                os._exit(1)

    def _install_signals(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        signal.set_wakeup_fd(self._wake_w.fileno(), warn_on_full_buffer=False)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._on_signal)

    def _on_signal(self, signum, frame) -> None:
        self._signalled += 1
        if self._signalled > 1:
            raise SystemExit(128 + signum)  # asked twice: stop now, whatever we are doing
        self.state = "stopping"
        self._stop.set()
        self._abort.set()

    # -- heartbeat ---------------------------------------------------------------------------

    def _write_heartbeat(self) -> None:
        topics = [p.stats() for p in list(self._outputs.values())] + [
            s.stats() for _, s in list(self._subs)
        ]
        registry.write_json(
            self._node_file,
            {
                "node": self.name,
                "pid": os.getpid(),
                "ppid": os.getppid(),
                "state": self.state,
                "uptime_s": time.monotonic() - self.started,
                "time": time.time(),
                "inputs": self._inputs,
                "outputs": {p: pub.topic for p, pub in list(self._outputs.items())},
                "services": sorted(self._servers),
                "topics": topics,
                "was_ready": getattr(self, "_said_ready", False),
            },
        )

    def _heartbeat_loop(self) -> None:
        gone_since = None
        while not self._closed:
            try:
                self._write_heartbeat()
            except Exception as e:  # a full disk must not kill the node's work
                self.log.debug("heartbeat not written: %s", e)
            if self._parent is not None and os.getppid() != self._parent:
                if gone_since is None:
                    gone_since = time.monotonic()
                    self.log.error("launcher (pid %d) is gone, stopping", self._parent)
                    self._stop.set()
                    self._abort.set()
                    try:
                        os.kill(os.getpid(), signal.SIGTERM)
                    except OSError:
                        pass
                elif time.monotonic() - gone_since > PARENT_GONE_GRACE_S:
                    os._exit(1)
            time.sleep(HEARTBEAT_S if gone_since is None else 0.2)

    # -- the API -----------------------------------------------------------------------------

    def output(self, port: str) -> Publisher:
        """The publisher of output ``port`` (created on first use)."""
        pub = self._outputs.get(port)
        if pub is None:
            topic = self._output_topics.get(port, f"{self.base_name}/{port}")
            pub = Publisher(
                self.run_dir,
                topic,
                self._policy.get(topic),
                node=self.name,
                bind=self._bind.get(topic),
                keys=self._keys,
                insecure=self._insecure,
                expect=self._expect.get(topic, 0),
                hwm=self._hwm.get(topic),
                stop_event=self._abort,
            )
            # a node sending before ready() is up: say so, or the launcher (waiting for this
            # node's ready) and this send (waiting for subscribers started after it) wait forever
            pub.before_send = self._ready_on_send
            self._outputs[port] = pub
        return pub

    def _ready_on_send(self) -> None:
        if self.state == "starting":
            self.ready()

    def subscribe(
        self, port: str, topic: str, policy: str | None = None, keep_frames: bool = False
    ) -> Subscriber:
        """Add an input at run time (the launch file's inputs are subscribed already);
        ``keep_frames`` keeps the wire frames in ``ev.msg.frames`` (recording, forwarding)."""
        sub = Subscriber(
            self.run_dir,
            topic,
            policy or self._policy.get(topic),
            node=self.name,
            keys=self._keys,
            hwm=self._hwm.get(topic),
            logger=self.log,
        )
        sub.keep_frames = keep_frames
        self._inputs.setdefault(port, []).append(topic)
        self._subs.append((port, sub))
        self._subs_changed = True
        return sub

    def input_policy(self, topic: str) -> str:
        for _, sub in self._subs:
            if sub.topic == topic:
                return sub.policy
        return self._policy.get(topic) or "lossless"

    def input_stats(self) -> list[dict]:
        return [sub.stats() for _, sub in self._subs]

    def ready(self) -> None:
        """Tell the launcher (and ``regolab nodes``) that this node is up."""
        for port in self._output_topics:  # wired outputs exist before we say ready
            self.output(port)
        if self.state == "starting":
            self.state = "ready"
        self._said_ready = True
        self._write_heartbeat()

    def timer(self, name: str, period_s: float) -> None:
        if not period_s > 0:
            raise ValueError(f"timer {name!r}: period must be > 0 s, got {period_s}")
        self._timers[name] = [time.monotonic() + period_s, float(period_s)]

    def service(self, name: str, handler: Callable[[dict], dict | None] | None = None) -> None:
        """Serve ``name``: ``handler(body) -> reply body`` runs inside ``events()``; without a
        handler the requests come as ``kind == "service"`` events to answer with ``ev.reply``."""
        self._servers[name] = ServiceServer(self.run_dir, name, self.name, handler)
        self._subs_changed = True

    def bind_socket(self, name: str, kind: int, endpoint: str) -> zmq.Socket:
        """A ZeroMQ socket of type ``kind`` bound on the fixed ``endpoint``, for peers outside
        regolab (a published protocol); the node reads and writes it itself. Under the topics'
        rule: a non-loopback tcp endpoint is CURVE (the node's keys, clients authorised in
        ``keys/authorized``) unless the node runs insecure. ``events()`` yields
        ``Event(name, "socket")`` when it is readable; it is closed with the node."""
        from .transport import _serve_curve, context, is_loopback

        sock = context().socket(kind)
        sock.linger = 0
        if not is_loopback(endpoint):
            if self._keys:
                _serve_curve(sock, Path(self._keys))
            elif not self._insecure:
                sock.close()
                raise TransportError(
                    f"{name}: refusing to bind {endpoint} (not loopback) without "
                    f"CURVE keys; give keys (regolab keys DIR) or insecure = true"
                )
        try:
            sock.bind(endpoint)
        except zmq.ZMQError as e:
            sock.close()
            raise TransportError(f"{name}: cannot bind {endpoint}: {e}") from None
        self._raw[name] = sock
        self._subs_changed = True
        return sock

    def call(self, service: str, fields: dict | None = None, timeout: float = 10.0) -> dict:
        """Call a service; returns the reply body. Raises ``ServiceError``."""
        client = self._clients.get(service)
        if client is None:
            client = self._clients[service] = ServiceClient(self.run_dir, service, self.name)
        return client.call(fields, timeout)

    def post(self, name: str) -> None:
        """From any thread: ``events()`` yields ``Event(name, "post")`` at once, even while it
        waits for input (a watchdog beside the loop hands it what to publish). Main-thread
        nodes only (the wake-up pipe is the signal handler's)."""
        self._posted.append(name)
        try:
            self._wake_w.send(b"\0")
        except (AttributeError, OSError):
            pass

    def stop(self) -> None:
        self.state = "stopping"
        self._stop.set()
        try:
            self._wake_w.send(b"\0")
        except (AttributeError, OSError):
            pass

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def events(self) -> Iterator[Event]:
        """Input messages, timer ticks and service requests until the node is asked to stop."""
        if self.state == "starting":
            self.ready()
        wake = getattr(self, "_wake_r", None)

        def make_poller():
            poller, socks = zmq.Poller(), {}
            for port, sub in self._subs:
                poller.register(sub.socket, zmq.POLLIN)
                socks[sub.socket] = ("input", port, sub)
            for name, srv in self._servers.items():
                poller.register(srv.socket, zmq.POLLIN)
                socks[srv.socket] = ("service", name, srv)
            for name, raw in self._raw.items():
                poller.register(raw, zmq.POLLIN)
                socks[raw] = ("socket", name, raw)
            if wake is not None:
                poller.register(wake, zmq.POLLIN)
            self._subs_changed = False
            return poller, socks

        poller, socks = make_poller()
        try:
            while not self._stop.is_set():
                if self._subs_changed:
                    poller, socks = make_poller()
                now = time.monotonic()
                wait = 0.25
                for due, _ in self._timers.values():
                    wait = min(wait, max(0.0, due - now))
                for _, sub in self._subs:
                    sub.send_releases()  # shared memory this node no longer reads
                    if sub.policy == "work":
                        sub.want()  # idle now: a work replica asks for the next job
                ready = dict(poller.poll(int(wait * 1000)))
                if self._stop.is_set():
                    break
                if wake is not None and wake.fileno() in ready:
                    try:
                        wake.recv(4096)
                    except OSError:
                        pass
                while self._posted:
                    yield Event(self._posted.popleft(), "post")
                    if self._stop.is_set():
                        return
                for _, sub in self._subs:
                    sub.maybe_refresh()
                    if sub.replaced:  # its policy became known: a new socket to poll
                        sub.replaced = False
                        self._subs_changed = True
                now = time.monotonic()
                for name, t in list(self._timers.items()):
                    if now >= t[0]:
                        # no catching up after a long computation: one tick, next one a period on
                        t[0] = max(t[0] + t[1], now)
                        yield Event(name, "timer")
                        if self._stop.is_set():
                            return
                for sock, kind_port in socks.items():
                    if sock not in ready:
                        continue
                    kind, port, obj = kind_port
                    if kind == "input":
                        try:
                            frames = obj.take()
                            if frames is None:
                                continue
                            msg = obj.decode(frames, obj.keep_frames)
                        except DecodeError as e:
                            self.log.error("dropped a bad message on %s: %s", obj.topic, e)
                            continue
                        yield Event(port, "input", msg, obj.topic)
                    elif kind == "socket":
                        yield Event(port, "socket")
                    else:
                        ident, req = obj.receive()
                        if req is None:
                            continue
                        if obj.handler is not None:
                            obj.handle(ident, req)
                        else:
                            yield Event(
                                port,
                                "service",
                                req,
                                port,
                                lambda body, error, o=obj, i=ident, r=req: o.reply(
                                    i, r, body, error
                                ),
                            )
                    if self._stop.is_set():
                        return
        finally:
            self.close()

    def close(self) -> None:
        """Close every socket (flushing lossless queues) and mark the node stopped."""
        if self._closed:
            return
        self.state = "stopped"
        # the inputs first: a node that reads no more says so, so that its publishers' flushes
        # do not wait for its acknowledgement while it waits in its own for theirs (nodes
        # stopped together, each the other's subscriber, both timed out)
        for _, sub in self._subs:
            sub.close()
        # after a stop request: a short flush, the launcher escalates to SIGKILL anyway
        linger = 1000 if self._signalled else FLUSH_S * 1000
        for pub in self._outputs.values():
            pub.close(linger if pub.policy != "latest" else 0)
        for srv in self._servers.values():
            srv.close()
        for raw in self._raw.values():
            raw.close(0)
        for cl in self._clients.values():
            cl.close()
        self._closed = True
        try:
            self._write_heartbeat()
        except OSError:
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


__all__ = ["Node", "Event", "ServiceError", "ParamError", "set_parent_death_signal"]
