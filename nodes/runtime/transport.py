"""Publishers and subscribers of topics: one class per delivery policy.

``Publisher(run_dir, topic, policy)`` and ``Subscriber(run_dir, topic, policy)`` make the class
of the topic's policy (``registry.POLICIES``; given, else its registered publishers' or the
launch file's, else ``lossless``). Each class's docstring says what it delivers, what it drops
and what blocks:

- ``lossless``: ``LosslessPublisher`` / ``LosslessSubscriber``: every message to every
  subscriber, the sender waits for slow ones (and for slow joiners).
- ``latest``: ``LatestPublisher`` / ``LatestSubscriber``: the newest message; drops are the
  policy, not a fault.
- ``work``: ``WorkPublisher`` / ``WorkSubscriber``: each message to one idle replica.

ZeroMQ delivers multipart messages whole, so a late subscriber never sees half a message, and a
lossless publisher is never blocked by a subscriber that has not registered yet.

Endpoints: ``ipc://`` in the run directory by default. ``bind="tcp://HOST:PORT"`` (PORT may be
``*``) for other hosts: a non-loopback HOST needs ``keys`` (a directory made by
``regolab keys``: CURVE, clients authorised through ZAP) unless ``insecure=True``.
"""

from __future__ import annotations

import atexit
import collections
import ipaddress
import itertools
import logging
import os
import threading
import time
import weakref
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import zmq

from messages import (
    DecodeError,
    Message,
    decode,
    encode,
    pack_frames,
    peek_header,
    unpack_frames,
)

from . import registry, shm

if TYPE_CHECKING:
    import numpy as np

log = logging.getLogger("regolab.transport")

LOSSLESS_HWM = 8  # messages per pipe and side; 8 x 6 MiB frames is already 48 MiB
WORK_QUEUE = 1000  # work: messages queued per replica on either side (credits bound them)
EOS = b"\xc1EOS"  # 0xc1 never starts a msgpack value: cannot be a message header
EOS_ACK = b"\x02ACK"
CREDIT = b"\x01C"  # work: a replica asks for one message (+ its shared-memory token and pid)
BYE = b"\x00B"  # work: a replica leaves
RELEASE_BATCH = 4  # shared-memory releases sent together while busy (a send has a fixed cost)
SHM_WAIT_S = 0.05  # how long a send waits for a shared-memory segment before it goes inline
JOIN_WAIT_S = 10.0  # how long a lossless send waits for a registered subscriber to connect
REPEAT_AFTER_S = (0.1, 1.0)  # latest: the last message sent again after each idle time (s)
_counter = itertools.count()
_auth_lock = threading.Lock()
_flush_registered = False
_authenticators: dict[int, Any] = {}


class TransportError(RuntimeError):
    """A topic cannot be published or subscribed as configured; the text says why."""


def context() -> zmq.Context:
    ctx: zmq.Context = zmq.Context.instance()
    global _flush_registered
    if not _flush_registered:
        _flush_registered = True
        atexit.register(_flush_at_exit)
    return ctx


def _flush_at_exit() -> None:
    """Deliver what lossless sockets still queue before the process ends: without this the
    ZeroMQ I/O thread dies with the interpreter and the last messages of a run are lost.
    Each socket keeps its own linger (60 s lossless and work, 0 latest), so this is bounded."""
    ctx: zmq.Context = zmq.Context.instance()
    repeater = _repeaters.get(os.getpid())
    if repeater is not None:
        repeater.stop()
    for auth in list(_authenticators.values()):
        try:
            auth.stop()
        except Exception:
            pass
    t = threading.Thread(target=ctx.destroy, daemon=True)
    t.start()
    t.join(15)


def is_loopback(endpoint: str) -> bool:
    if not endpoint.startswith("tcp://"):
        return True
    host = endpoint[len("tcp://") :].rsplit(":", 1)[0].strip("[]")
    if host in ("localhost",):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # '*', an interface name or a host name: may be reachable from outside


def _check_policy(policy: str, topic: str) -> str:
    if policy not in registry.POLICIES:
        raise TransportError(
            f"topic {topic!r}: unknown policy {policy!r} (one of {', '.join(registry.POLICIES)})"
        )
    return policy


def _check_topic(topic: Any) -> str:
    if not isinstance(topic, str) or not topic or topic.startswith("/"):
        raise TransportError(f"bad topic name {topic!r}")
    return topic


def _check_class_policy(obj: Publisher | Subscriber, policy: str | None) -> None:
    """A policy class made directly (``LatestPublisher(...)``) with another policy named."""
    if policy and policy != obj.policy:
        _check_policy(policy, obj.topic)
        raise TransportError(
            f"topic {obj.topic!r}: {type(obj).__name__} carries policy {obj.policy!r}, "
            f"not {policy!r} (Publisher(...) / Subscriber(...) choose the class)"
        )


def _nbytes(frames: list) -> int:
    return sum(
        len(f) if isinstance(f, (bytes, memoryview)) else getattr(f, "nbytes", 0) for f in frames
    )


def _key_file(keys: Path, name: str) -> Path:
    path = Path(keys) / name
    if not path.is_file():
        raise TransportError(
            f"CURVE key file {path} is missing (make the keys with `regolab keys {keys}`)"
        )
    return path


def _start_zap(ctx: zmq.Context, keys: Path) -> str:
    """The ZAP domain that authorises the clients of ``keys``: one authenticator per context,
    one domain per key directory (publishers of one process may serve different keys)."""
    from zmq.auth.thread import ThreadAuthenticator

    domain = str(Path(keys).absolute())
    with _auth_lock:
        auth = _authenticators.get(id(ctx))
        if auth is None:
            auth = ThreadAuthenticator(ctx, log=logging.getLogger("regolab.zap"))
            auth.start()
            _authenticators[id(ctx)] = auth
        auth.configure_curve(domain=domain, location=str(Path(keys) / "authorized"))
    return domain


def _serve_curve(sock: zmq.Socket, keys: Path) -> str:
    import zmq.auth

    public, secret = zmq.auth.load_certificate(str(_key_file(keys, "server.key_secret")))
    sock.zap_domain = _start_zap(sock.context, keys).encode()
    sock.curve_secretkey = secret
    sock.curve_publickey = public
    sock.curve_server = True
    return public.decode()


def _client_curve(sock: zmq.Socket, keys: Path, server_key: str | None) -> None:
    import zmq.auth

    public, secret = zmq.auth.load_certificate(str(_key_file(keys, "client.key_secret")))
    if server_key is None:
        server_key = zmq.auth.load_certificate(str(_key_file(keys, "server.key")))[0].decode()
    sock.curve_secretkey = secret
    sock.curve_publickey = public
    sock.curve_serverkey = server_key.encode()


# -- publishers ------------------------------------------------------------------------------


class Publisher:
    """Publishes messages on one topic; ``Publisher(...)`` makes the class of its policy.

    ``Publisher(run_dir, topic, policy=None, node="", bind=None, keys=None, insecure=False,
    expect=0, hwm=None)``: ``policy`` defaults to the launch file's for the topic, else
    ``lossless``; ``expect`` subscribers must connect before the first send (the launcher
    sets it from the launch file). ``send(type, fields=, arrays=, sim_time=, frame_id=)``
    returns the sequence number; ``send_frames(frames)`` republishes encoded frames as they are.
    """

    policy = ""  # each subclass's
    linger_ms = 60_000  # close() flushes this long
    uses_shm = True  # large frames over ipc:// travel in shared memory

    def __new__(
        cls, run_dir: str | os.PathLike | None, topic: str, policy: str | None = None, **_: Any
    ) -> Publisher:
        if cls is Publisher:
            _check_topic(topic)
            policy = policy or registry.topic_policy(registry.resolve_run_dir(run_dir), topic)
            cls = PUBLISHERS[_check_policy(policy or "lossless", topic)]
        return super().__new__(cls)

    def __init__(
        self,
        run_dir: str | os.PathLike | None,
        topic: str,
        policy: str | None = None,
        *,
        node: str = "",
        bind: str | None = None,
        keys: str | os.PathLike | None = None,
        insecure: bool = False,
        expect: int = 0,
        hwm: int | None = None,
        stop_event: threading.Event | None = None,
    ):
        self.topic = _check_topic(topic)
        _check_class_policy(self, policy)
        self.run_dir = registry.resolve_run_dir(run_dir)
        self.node = node or f"pid{os.getpid()}"
        self.seq = 0
        self.sent = 0
        self.bytes = 0
        self.types: list[str] = []
        self.started = time.monotonic()
        self._expect = int(expect)
        self._n_subs = 0
        self._sub_check = 0.0
        self._registered = 0
        self._given_up = -1
        self.before_send: Any = None  # the node's hook: a node that sends is up (Node.output)
        self._stop = stop_event or threading.Event()
        sock = self._make_socket(context(), hwm)
        sock.rcvhwm = 1000
        sock.linger = self.linger_ms
        sock.sndtimeo = 100  # blocking sends wake up to check for stop and new subscribers
        server_key = None
        if bind is None:
            bind = registry.ipc_endpoint(self.run_dir, f"{topic}.{os.getpid()}.{next(_counter)}")
        if not is_loopback(bind):
            if keys:
                server_key = _serve_curve(sock, Path(keys))
            elif not insecure:
                self._close_socket(sock)
                raise TransportError(
                    f"topic {topic!r}: refusing to bind {bind} (not loopback) without CURVE keys; "
                    f"give keys (regolab keys DIR) or set insecure = true"
                )
        try:
            sock.bind(bind)
        except zmq.ZMQError as e:
            self._close_socket(sock)
            raise TransportError(f"topic {topic!r}: cannot bind {bind}: {e}") from None
        self.endpoint = sock.getsockopt_string(zmq.LAST_ENDPOINT).replace("0.0.0.0", "127.0.0.1")
        self.socket = sock
        self._reg = registry.entry_file(self.run_dir, "topics", topic)
        self._server_key = server_key
        self.pool: shm.SegmentPool | None = None
        shm_dir = shm.shm_dir()
        if self.endpoint.startswith("ipc://") and self.uses_shm and shm_dir is not None:
            self.pool = shm.SegmentPool(shm_dir, shm.segment_prefix(self.run_dir))
        self._register()

    def _make_socket(self, ctx: zmq.Context, hwm: int | None) -> zmq.Socket:
        raise NotImplementedError

    def _close_socket(self, sock: zmq.Socket) -> None:
        """A socket that could not be bound."""
        sock.close(0)

    def _register(self) -> None:
        registry.write_json(
            self._reg,
            {
                "topic": self.topic,
                "endpoint": self.endpoint,
                "policy": self.policy,
                "node": self.node,
                "pid": os.getpid(),
                "types": self.types,
                "server_key": self._server_key,
            },
        )

    # -- subscriber accounting -------------------------------------------------------------

    def _drain_subscriptions(self) -> None:
        """Take in what the subscribers sent upstream (non-blocking) and count them."""
        raise NotImplementedError

    def _needed(self) -> int:
        now = time.monotonic()
        if now - self._sub_check >= 0.2:
            self._sub_check = now
            self._registered = len(registry.subscribers(self.run_dir, self.topic))
        return max(self._expect, self._registered)

    def wait_for_subscribers(self, n: int | None = None, timeout: float | None = None) -> bool:
        """Block until ``n`` subscribers are connected; by default the launcher's expected
        count (no time limit) or the subscribers registered in the run dir (each new count
        waited for at most ``JOIN_WAIT_S``, so a subscriber that cannot connect, e.g. one
        without an authorised key, does not stop the topic)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        t0 = last_note = time.monotonic()
        while not self._stop.is_set():
            self._drain_subscriptions()
            need = self._needed() if n is None else n
            if self._n_subs >= need:
                return True
            now = time.monotonic()
            if n is None and self._expect <= self._n_subs and need <= self._given_up:
                return True
            if n is None and self._expect <= self._n_subs and now - t0 > JOIN_WAIT_S:
                log.warning(
                    "%s: %d subscriber(s) registered for %s but %d connected after %.0f s; "
                    "sending on",
                    self.node,
                    need,
                    self.topic,
                    self._n_subs,
                    JOIN_WAIT_S,
                )
                self._given_up = need
                return True
            if deadline is not None and now > deadline:
                return False
            if now - last_note > 5:
                log.info(
                    "%s: waiting for %d subscriber(s) on %s, %d connected",
                    self.node,
                    need,
                    self.topic,
                    self._n_subs,
                )
                last_note = now
            self._idle(50)
        return False

    def _idle(self, ms: int) -> None:
        """Wait up to ``ms`` ms while ZeroMQ takes in subscribers."""
        self.socket.poll(ms, zmq.POLLIN)

    @property
    def n_subscribers(self) -> int:
        self._drain_subscriptions()
        return self._n_subs

    # -- sending -----------------------------------------------------------------------------

    def send(
        self,
        mtype: str,
        fields: Mapping | None = None,
        arrays: Mapping | None = None,
        *,
        sim_time: float | None = None,
        frame_id: str = "",
        mono_ns: int | None = None,
    ) -> int:
        """Encode and publish one message; returns its sequence number. Raises
        ``messages.EncodeError`` if it does not match its schema."""
        frames = encode(
            mtype,
            fields,
            arrays,
            seq=self.seq,
            mono_ns=mono_ns,
            sim_time=sim_time,
            source=self.node,
            frame_id=frame_id,
        )
        if mtype not in self.types:
            self.types.append(mtype)
            self._register()
        self.send_frames(frames)
        return self.seq - 1

    def send_frames(self, frames: list) -> None:
        """Publish already encoded frames (replay, forwarding); no re-encoding."""
        if self.before_send is not None:
            self.before_send()
        self._deliver(frames)

    def _deliver(self, frames: list) -> None:
        raise NotImplementedError

    def _sent(self, frames: list) -> None:
        self.seq += 1
        self.sent += 1
        self.bytes += _nbytes(frames)

    def free_replicas(self) -> int:
        """Work topics: the replicas that asked for a message and have none; while it is
        above 0 a ``send`` hands its message over at once instead of waiting. A producer
        that must keep taking its own inputs (a scheduler) sends only then."""
        raise TransportError(
            f"topic {self.topic!r}: free_replicas is for work topics, not {self.policy}"
        )

    def _wait_for_release(self) -> None:
        """Every shared-memory segment is taken: take in subscriber messages (releases among
        them) for up to ``SHM_WAIT_S``, or until one segment came back."""
        assert self.pool is not None
        released = self.pool.released
        deadline = time.monotonic() + SHM_WAIT_S
        while self.pool.released == released and not self._stop.is_set():
            left = deadline - time.monotonic()
            if left <= 0:
                return
            self.socket.poll(max(1, int(left * 1000)), zmq.POLLIN)
            self._drain_subscriptions()

    def loan(self, shape, dtype="uint8") -> np.ndarray | None:
        """A writable array in shared memory (ipc topics) to fill and then send as one of a
        message's arrays: the send copies nothing. None if this topic has no shared memory or
        none is free: allocate normally then. Write nothing into it after the send."""
        import numpy as np

        dt = np.dtype(dtype)
        n = int(np.prod(shape)) * dt.itemsize
        if self.pool is None or n < shm.MIN_FRAME_BYTES:
            return None
        self._drain_subscriptions()
        buf = self.pool.loan(n, wait=self._wait_for_release)
        return None if buf is None else buf.view(dt).reshape(shape)

    def stats(self) -> dict:
        """Counters; ``rate_hz`` over the time since the previous call (the heartbeat's 1 s)."""
        now = time.monotonic()
        t, n = getattr(self, "_last_stats", (self.started, 0))
        self._last_stats = (now, self.sent)
        out = {
            "topic": self.topic,
            "policy": self.policy,
            "types": self.types,
            "sent": self.sent,
            "bytes": self.bytes,
            "rate_hz": (self.sent - n) / max(now - t, 1e-9),
            "endpoint": self.endpoint,
            "subscribers": self._n_subs,
            "direction": "out",
        }
        if self.pool is not None:
            out["shm"] = self.pool.stats()
        return out

    def flush(self, timeout: float = 10.0) -> bool:
        """Wait until every subscriber has taken every message sent so far (at most
        ``timeout`` s); False if some did not."""
        raise NotImplementedError

    def close(self, linger: int | None = None) -> None:
        """Unregister and close; what is sent is flushed first (``linger`` ms, default the
        policy's ``linger_ms``)."""
        registry.remove(self._reg)
        if self.socket.closed:
            return
        if linger is None:
            linger = self.linger_ms
        flushed = True
        if linger and linger > 0 and self.sent:
            flushed = self.flush(linger / 1000)
        self.socket.close(max(linger or 0, 0))
        if self.pool is not None and flushed:
            # every subscriber has its messages, so has mapped their segments: unlinking
            # frees nothing it still reads. Not flushed: the launcher removes them at the end.
            self.pool.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class LosslessPublisher(Publisher):
    """``lossless``: every message reaches every subscriber connected when it is sent, in order.

    Delivered: everything, to each connected subscriber (XPUB with ``ZMQ_XPUB_NODROP``).
    Dropped: nothing; a subscriber that joins later gets the messages from then on.
    Blocks: ``send`` while a subscriber's queue (``hwm`` messages per side, default
    ``LOSSLESS_HWM``) is full, until it has room or the node is stopped (then
    ``TransportError``); before each send until every live subscriber registered in the run dir
    has connected (each new count waited for at most ``JOIN_WAIT_S``) and, before the first
    send, the ``expect`` the launcher gave, so that no message is lost to a slow joiner.
    ``flush`` / ``close`` until each subscriber acknowledged an end-of-stream marker: ZeroMQ
    drops what a subscriber has not taken when the connection closes.
    """

    policy = "lossless"

    def __init__(self, *args: Any, **kwargs: Any):
        self._token = os.urandom(8)  # names this publisher's end-of-stream marker
        self._acks = 0
        super().__init__(*args, **kwargs)

    def _make_socket(self, ctx: zmq.Context, hwm: int | None) -> zmq.Socket:
        sock = ctx.socket(zmq.XPUB)
        sock.setsockopt(zmq.XPUB_VERBOSER, 1)  # every (un)subscription: count the subscribers
        sock.setsockopt(zmq.XPUB_NODROP, 1)
        sock.sndhwm = LOSSLESS_HWM if hwm is None else hwm
        return sock

    def _drain_subscriptions(self) -> None:
        while True:
            try:
                ev = self.socket.recv(zmq.NOBLOCK)
            except zmq.Again:
                return
            if ev[1:2] == shm.TOKEN_TOPIC and ev[:1] in (b"\x00", b"\x01"):
                # a Subscriber's second subscription names it for the shared-memory books
                reader = shm.parse_reader(ev, 2)
                if reader is not None and self.pool is not None:
                    if ev[:1] == b"\x01":
                        self.pool.reader_joined(*reader)
                    else:
                        self.pool.reader_left(reader[0])
            elif ev[:1] == b"\x01":
                self._n_subs += 1
            elif ev[:1] == b"\x00":
                self._n_subs = max(0, self._n_subs - 1)
            elif ev == EOS_ACK + self._token:
                self._acks += 1
            elif ev[:2] == shm.RELEASE and self.pool is not None:
                self.pool.release(ev)

    def _deliver(self, frames: list) -> None:
        self.wait_for_subscribers()
        self._expect = 0  # the launcher's count is a start-up barrier only
        wire = self.pool.put(frames, wait=self._wait_for_release) if self.pool is not None else None
        while True:
            try:
                self.socket.send_multipart(wire or frames, copy=False)
                break
            except zmq.Again:
                # a slow subscriber's queue is full: it throttles us
                if self._stop.is_set():
                    if wire and self.pool is not None:
                        self.pool.undo(wire)
                    raise TransportError(
                        f"topic {self.topic!r}: stopped while waiting to send"
                    ) from None
                self._drain_subscriptions()
                # wait for room instead of spinning: on 2 cores a spinning sender takes the
                # CPU the subscriber needs to empty its queue
                self.socket.poll(5, zmq.POLLOUT)
        self._sent(frames)

    def flush(self, timeout: float = 10.0) -> bool:
        """Wait until every connected subscriber has taken every message sent so far.

        Sends an end-of-stream marker (never shown to applications) and waits for each
        subscriber's acknowledgement."""
        if self.socket.closed:
            return True
        self._drain_subscriptions()
        n = self._n_subs
        if n == 0:
            return True
        deadline = time.monotonic() + timeout
        self._acks = 0
        while True:
            try:
                self.socket.send(EOS + self._token)
                break
            except zmq.Again:
                if time.monotonic() > deadline:
                    return False
                self._drain_subscriptions()
        last_note = time.monotonic()
        while self._acks < min(n, self._n_subs):
            if time.monotonic() - last_note > 5:
                log.info(
                    "%s: waiting for %d subscriber(s) of %s to take the last messages",
                    self.node,
                    min(n, self._n_subs) - self._acks,
                    self.topic,
                )
                last_note = time.monotonic()
            left = deadline - time.monotonic()
            if left <= 0:
                log.warning(
                    "%s: %d of %d subscriber(s) of %s did not take the last messages within %.0f s",
                    self.node,
                    min(n, self._n_subs) - self._acks,
                    n,
                    self.topic,
                    timeout,
                )
                return False
            self.socket.poll(int(min(left, 0.1) * 1000) + 1, zmq.POLLIN)
            self._drain_subscriptions()
        return True


class LatestPublisher(Publisher):
    """``latest``: each subscriber gets the newest message, and the last one sent arrives.

    Delivered: the newest message at the time a subscriber takes one (PUB with
    ``ZMQ_CONFLATE``: the queue to each subscriber holds one whole message), and the last
    one sent to each subscriber connected when it was sent: it is sent again once the topic has
    been idle ``REPEAT_AFTER_S`` (``LatestSubscriber`` hands a message over once).
    Dropped: every older message a subscriber has not taken yet (the policy, not a fault), and
    what is queued when the publisher closes (linger 0).
    Blocks: never; ``wait_for_subscribers`` only when asked. CONFLATE holds single-frame
    messages, so a message travels packed in one frame (``messages.pack_frames``, one copy at
    the sender), never in shared memory. The socket is used under ``_lock``: the repeats are
    sent from ``_Repeater``'s thread.
    """

    policy = "latest"
    linger_ms = 0
    uses_shm = False

    def _make_socket(self, ctx: zmq.Context, hwm: int | None) -> zmq.Socket:
        # CONFLATE (PUB, not XPUB, supports it): the queue to each subscriber holds the newest
        # message only, so an older one is what is dropped
        sock = ctx.socket(zmq.PUB)
        sock.conflate = 1
        sock.sndhwm = 1
        self._monitor = sock.get_monitor_socket(zmq.EVENT_ACCEPTED | zmq.EVENT_DISCONNECTED)
        self._lock = threading.Lock()
        self._last: list | None = None  # the last message sent, packed, until it is repeated
        self._repeats = 0  # how many of REPEAT_AFTER_S are done for it
        self.repeat_at: float | None = None  # monotonic time of its next repeat
        _repeater().add(self)
        return sock

    def _close_socket(self, sock: zmq.Socket) -> None:
        sock.disable_monitor()
        self._monitor.close(0)
        sock.close(0)

    def _drain_subscriptions(self) -> None:
        from zmq.utils.monitor import recv_monitor_message

        while self._monitor.poll(0):
            ev = recv_monitor_message(self._monitor)["event"]
            self._n_subs += (
                1 if ev == zmq.EVENT_ACCEPTED else -1 if ev == zmq.EVENT_DISCONNECTED else 0
            )

    def _idle(self, ms: int) -> None:
        self._monitor.poll(ms)  # not the socket: the repeater's thread may be sending on it

    def _deliver(self, frames: list) -> None:
        self._drain_subscriptions()
        packed = [pack_frames(frames)]
        with self._lock:
            self.socket.send_multipart(packed, copy=False)  # a PUB socket never blocks
            self._last, self._repeats = packed, 0
            self._schedule()
            at = self.repeat_at
        self._sent(packed)
        if at is not None:
            _repeater().due(at)

    def repeat(self, now: float) -> None:
        """Send the last message again if it is due (the repeater's thread calls this).

        Why: a CONFLATE queue is a double buffer (libzmq's ``dbuffer_t``); a message written
        while the reading thread holds its lock stays in the back buffer until the next write,
        so without a later message the last one of a burst can wait there for ever."""
        with self._lock:
            last, at = self._last, self.repeat_at
            if last is None or at is None or now < at or self.socket.closed:
                return
            self.socket.send_multipart(last, copy=False)
            self._repeats += 1
            self._schedule()

    def _schedule(self) -> None:
        if self._repeats < len(REPEAT_AFTER_S):
            self.repeat_at = time.monotonic() + REPEAT_AFTER_S[self._repeats]
        else:
            self._last, self.repeat_at = None, None

    def flush(self, timeout: float = 10.0) -> bool:
        return True  # nothing to wait for: what is not taken is dropped by policy

    def close(self, linger: int | None = None) -> None:
        with self._lock:
            self._last, self.repeat_at = None, None
            if not self.socket.closed:
                self.socket.disable_monitor()
                self._monitor.close(0)
            super().close(linger)


class _Repeater:
    """The thread (one per process) that calls ``LatestPublisher.repeat`` when one is due.

    Holds its publishers weakly: a publisher dropped without ``close`` is not kept alive."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._pubs: weakref.WeakSet[LatestPublisher] = weakref.WeakSet()
        self._wake_at: float | None = None  # when the thread wakes by itself (None: never)
        self._stopped = False
        self._thread = threading.Thread(target=self._run, name="regolab-latest-repeat", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """No more repeats (at exit, before the context closes the sockets under it)."""
        with self._cond:
            self._stopped = True
            self._cond.notify()
        self._thread.join(1.0)

    def add(self, pub: LatestPublisher) -> None:
        with self._cond:
            self._pubs.add(pub)

    def due(self, at: float) -> None:
        """A publisher has a repeat due at ``at`` (monotonic): the thread is awake by then."""
        with self._cond:
            if self._wake_at is None or at < self._wake_at:
                self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                due = [p.repeat_at for p in self._pubs if p.repeat_at is not None]
                self._wake_at = min(due) if due else None
                wait = None if self._wake_at is None else max(0.0, self._wake_at - time.monotonic())
                if not self._stopped:
                    self._cond.wait(wait)
                if self._stopped:
                    return
                self._wake_at = None
                pubs = list(self._pubs)
            now = time.monotonic()
            for p in pubs:
                try:
                    p.repeat(now)
                except zmq.ZMQError as e:  # its context is being torn down at exit
                    log.debug("repeat on %s: %s", p.topic, e)


_repeaters: dict[int, _Repeater] = {}


def _repeater() -> _Repeater:
    """This process's repeater (a forked child makes its own: threads do not survive a fork)."""
    r = _repeaters.get(os.getpid())
    if r is None:
        r = _repeaters[os.getpid()] = _Repeater()
    return r


class WorkPublisher(Publisher):
    """``work``: each message goes to exactly one replica, one that asked for work.

    Delivered: every message, to one subscriber (a replica) that is idle: a replica asks for a
    message when its event loop polls (a credit) and the publisher hands it one (ROUTER/DEALER),
    so a busy replica is never handed more. A replica gone before the send: the next one.
    Dropped: only a message a replica held when it was killed.
    Blocks: ``send`` while no replica is free (``free_replicas`` says if one is), until one
    asks or the node is stopped (then ``TransportError``); ``flush`` / ``close`` until each
    replica has taken what it was given (given up after ``JOIN_WAIT_S`` without progress).
    """

    policy = "work"

    def __init__(self, *args: Any, **kwargs: Any):
        self._credits: collections.deque[bytes] = collections.deque()
        self._given: dict[bytes, int] = {}  # replica -> messages not yet taken
        self._work_tokens: dict[bytes, bytes] = {}  # replica -> its shared-memory token
        super().__init__(*args, **kwargs)

    def _make_socket(self, ctx: zmq.Context, hwm: int | None) -> zmq.Socket:
        sock = ctx.socket(zmq.ROUTER)
        sock.router_mandatory = 1  # a replica gone: an error, not a silent drop
        sock.sndhwm = WORK_QUEUE if hwm is None else hwm
        return sock

    def _drain_subscriptions(self) -> None:
        while True:
            try:
                ident, what = self.socket.recv_multipart(zmq.NOBLOCK)[:2]
            except zmq.Again:
                return
            except ValueError:
                continue
            if what[:2] == CREDIT:
                self._given[ident] = 0  # asking again: it has taken what it was given
                self._credits.append(ident)
                reader = shm.parse_reader(what, 2)
                if reader is not None and self.pool is not None:
                    self._work_tokens[ident] = reader[0]
                    self.pool.reader_joined(*reader)
            elif what[:2] == shm.RELEASE:
                if self.pool is not None:
                    self.pool.release(what)
            elif what == BYE:
                self._given.pop(ident, None)
                self._credits = collections.deque(c for c in self._credits if c != ident)
                self._reader_left(ident)
            self._n_subs = len(self._given)

    def wait_for_subscribers(self, n: int | None = None, timeout: float | None = None) -> bool:
        return True  # a send waits for a free replica instead

    def free_replicas(self) -> int:
        self._drain_subscriptions()
        return len({c for c in self._credits if c in self._given})

    def _deliver(self, frames: list) -> None:
        last_note = time.monotonic()
        while True:
            self._drain_subscriptions()
            while self._credits:
                ident = self._credits.popleft()
                if ident not in self._given:
                    continue
                token = self._work_tokens.get(ident)
                wire = (
                    self.pool.put(frames, {token}, wait=self._wait_for_release)
                    if self.pool is not None and token
                    else None
                )
                try:
                    self.socket.send_multipart([ident, *(wire or frames)], copy=False)
                except zmq.ZMQError as e:
                    if wire and self.pool is not None:
                        self.pool.undo(wire)
                    if e.errno != zmq.EHOSTUNREACH:
                        raise
                    self._given.pop(ident, None)  # that replica is gone: the next one
                    self._reader_left(ident)
                    continue
                self._given[ident] += 1
                self._sent(frames)
                return
            if self._stop.is_set():
                raise TransportError(
                    f"topic {self.topic!r}: stopped while waiting for a free replica"
                )
            if time.monotonic() - last_note > 5:
                log.info(
                    "%s: waiting for a free replica on %s (%d known)",
                    self.node,
                    self.topic,
                    len(self._given),
                )
                last_note = time.monotonic()
            self.socket.poll(100, zmq.POLLIN)

    def _reader_left(self, ident: bytes) -> None:
        token = self._work_tokens.pop(ident, None)
        if token is not None and self.pool is not None:
            self.pool.reader_left(token)

    def flush(self, timeout: float = 10.0) -> bool:
        """Wait until each replica has taken what it was given."""
        if self.socket.closed:
            return True
        deadline = time.monotonic() + timeout
        stalled = time.monotonic() + JOIN_WAIT_S
        left = sum(self._given.values())
        while any(self._given.values()):
            if sum(self._given.values()) < left:
                left, stalled = sum(self._given.values()), time.monotonic() + JOIN_WAIT_S
            # a replica killed while holding a message never answers: give up when stalled
            if time.monotonic() > min(deadline, stalled):
                log.warning(
                    "%s: replicas of %s did not take %d message(s) within %.0f s",
                    self.node,
                    self.topic,
                    sum(self._given.values()),
                    timeout,
                )
                return False
            self.socket.poll(100, zmq.POLLIN)
            self._drain_subscriptions()
        return True


PUBLISHERS: dict[str, type[Publisher]] = {
    "lossless": LosslessPublisher,
    "latest": LatestPublisher,
    "work": WorkPublisher,
}


# -- subscribers -----------------------------------------------------------------------------


class Subscriber:
    """Receives the messages of one topic from all of its publishers, found in the run dir;
    ``Subscriber(...)`` makes the class of its policy.

    ``Subscriber(run_dir, topic, policy=None, node="", endpoint=None, keys=None,
    server_key=None, hwm=None)``; ``recv(timeout=None)`` -> ``messages.Message`` or None on
    timeout (raises ``messages.DecodeError`` for a bad message); ``recv_frames`` gives the raw
    frames. New publishers are picked up by ``refresh()``, which ``recv`` calls at most every
    0.25 s. A subscriber made before any publisher or the launch file names the topic's
    policy is a provisional ``LosslessSubscriber``: the first publisher found makes it the
    subscriber of that publisher's policy (a new socket; ``replaced`` tells event loops).
    A publisher of another policy than the subscriber's is not connected (an error logged).
    """

    policy = ""  # each subclass's
    _policy_known = True

    def __new__(
        cls, run_dir: str | os.PathLike | None, topic: str, policy: str | None = None, **_: Any
    ) -> Subscriber:
        if cls is not Subscriber:
            return super().__new__(cls)
        known = policy or registry.topic_policy(registry.resolve_run_dir(run_dir), topic)
        obj = super().__new__(SUBSCRIBERS[_check_policy(known or "lossless", topic)])
        # unknown yet (no publisher, no launch file): lossless until the first publisher says
        obj._policy_known = known is not None
        return obj

    def __init__(
        self,
        run_dir: str | os.PathLike | None,
        topic: str,
        policy: str | None = None,
        *,
        node: str = "",
        endpoint: str | None = None,
        keys: str | os.PathLike | None = None,
        server_key: str | None = None,
        hwm: int | None = None,
        register: bool = True,
        logger: logging.Logger | None = None,
    ):
        self.topic = topic
        _check_class_policy(self, policy)
        self.run_dir = registry.resolve_run_dir(run_dir)
        self.node = node or f"pid{os.getpid()}"
        self.log = logger or log
        self.keys = Path(keys) if keys else None
        self.server_key = server_key
        self._hwm = hwm
        self._shm_token = os.urandom(8)
        self._shm = shm.SegmentReader(self._shm_token)
        self.socket = self._new_socket()
        self.replaced = False  # set when the socket was re-made (event loops re-poll)
        self.connected: dict[str, str] = {}  # endpoint -> policy
        self.keep_frames = False
        self.received = 0
        self.gaps = 0
        self.lost = 0
        self.started = time.monotonic()
        self._last_seq: dict[str, int] = {}
        self._refreshed = 0.0
        self._reg: Path | None = None
        if endpoint:
            self._connect(endpoint, self.policy, server_key)
        if register:
            self._reg = registry.entry_file(self.run_dir, "subs", topic)
            registry.write_json(
                self._reg,
                {"topic": topic, "node": self.node, "pid": os.getpid(), "policy": self.policy},
            )
        self.refresh()

    def _new_socket(self) -> zmq.Socket:
        self._mech: str | None = None  # the socket's security, set by its first connect
        sock = self._make_socket(context())
        sock.linger = 0
        return sock

    def _make_socket(self, ctx: zmq.Context) -> zmq.Socket:
        raise NotImplementedError

    def _connect(self, endpoint: str, policy: str, server_key: str | None) -> None:
        if (
            policy != self.policy
            and not self._policy_known
            and not self.connected
            and policy in registry.POLICIES
        ):
            self.socket.close(0)
            self.__class__ = SUBSCRIBERS[policy]
            self.socket = self._new_socket()
            self.replaced = True
        self._policy_known = True
        if policy != self.policy:
            self.log.error(
                "%s: publisher %s of %s uses policy %s, this subscriber %s: not connected",
                self.node,
                endpoint,
                self.topic,
                policy,
                self.policy,
            )
            self.connected[endpoint] = policy
            return
        curve = server_key is not None or (self.keys is not None and not is_loopback(endpoint))
        if curve and not self.keys:
            self.log.error(
                "%s: %s of %s needs CURVE keys: not connected", self.node, endpoint, self.topic
            )
            self.connected[endpoint] = policy
            return
        mech = "curve" if curve else "null"
        if self._mech not in (None, mech):
            # ZeroMQ applies a socket's security to every later connect
            self.log.error(
                "%s: publishers of %s mix CURVE and plain endpoints: %s not connected",
                self.node,
                self.topic,
                endpoint,
            )
            self.connected[endpoint] = policy
            return
        if curve and self._mech is None and self.keys is not None:
            _client_curve(self.socket, self.keys, server_key)
        self._mech = mech
        self.socket.connect(endpoint)
        self.connected[endpoint] = policy
        self._joined()

    def _joined(self) -> None:
        """A publisher was connected."""

    def refresh(self) -> None:
        self._refreshed = time.monotonic()
        for pub in registry.publishers(self.run_dir, self.topic):
            ep = pub.get("endpoint")
            if isinstance(ep, str) and ep not in self.connected:
                self._connect(ep, pub.get("policy", "lossless"), pub.get("server_key"))

    def maybe_refresh(self) -> None:
        if time.monotonic() - self._refreshed > 0.25:
            self.refresh()

    def want(self) -> None:
        """work: ask for the next message(s); the event loop calls this when it is idle."""

    def recv_frames(self, timeout: float | None = None) -> list | None:
        """The next message's frames (the newest one for ``latest``), or None after timeout s."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            self.maybe_refresh()
            self.send_releases()  # before waiting: a publisher may wait for them
            self.want()
            wait = (
                250
                if deadline is None
                else max(0, min(250, int((deadline - time.monotonic()) * 1000)))
            )
            if self.socket.poll(wait, zmq.POLLIN):
                frames = self.take()
                if frames is not None:
                    return frames
            if deadline is not None and time.monotonic() >= deadline:
                return None

    def _recv(self) -> list | None:
        try:
            return self.socket.recv_multipart(zmq.NOBLOCK, copy=False)
        except zmq.Again:
            return None

    def _release_copies(self) -> int:
        """How many sends reach every publisher with one upstream message."""
        return 1  # XSUB sends upstream messages to every publisher

    def send_releases(self) -> None:
        """Tell the publishers which shared-memory segments this process no longer reads."""
        if not self._shm.queue:
            return
        for msg in self._shm.releases():
            for _ in range(self._release_copies()):
                try:
                    self.socket.send(msg, zmq.NOBLOCK)
                except zmq.ZMQError:
                    break

    def take(self) -> list | None:
        """The frames of a message that is already queued (non-blocking), or None. Raises
        ``messages.DecodeError`` if its shared memory cannot be read."""
        if len(self._shm.queue) >= RELEASE_BATCH:
            self.send_releases()
        frames = self._recv()
        if frames is None:
            return None
        self.received += 1
        if frames[0].buffer[: len(shm.SHM_MARK)] == shm.SHM_MARK:
            return self._shm.open(frames)
        return frames

    def decode(self, frames: list, keep_frames: bool = False) -> Message:
        msg = decode(frames, keep_frames=keep_frames)
        self.check_sequence(msg)
        return msg

    def check_sequence(self, msg: Message) -> None:
        """Lossless topics count the gaps in each publisher's sequence numbers."""

    def recv(self, timeout: float | None = None, keep_frames: bool = False) -> Message | None:
        frames = self.recv_frames(timeout)
        return None if frames is None else self.decode(frames, keep_frames)

    def stats(self) -> dict:
        now = time.monotonic()
        t, n = getattr(self, "_last_stats", (self.started, 0))
        self._last_stats = (now, self.received)
        return {
            "topic": self.topic,
            "policy": self.policy,
            "received": self.received,
            "rate_hz": (self.received - n) / max(now - t, 1e-9),
            "gaps": self.gaps,
            "lost": self.lost,
            "publishers": len(self.connected),
            "direction": "in",
        }

    def close(self) -> None:
        if self._reg is not None:
            registry.remove(self._reg)
        if self.socket.closed:
            return
        self.send_releases()
        self._close_socket()

    def _close_socket(self) -> None:
        self.socket.close(0)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class LosslessSubscriber(Subscriber):
    """``lossless``: every message of each publisher, in the order it was sent.

    Delivered: everything its publishers send from the moment it is connected (they wait for
    it to connect once it is registered in the run dir).
    Dropped: nothing; a gap in a publisher's sequence numbers (a publisher that dropped, or
    restarted) is logged and counted in ``gaps`` and ``lost``.
    Blocks: its publishers, while its queue (``hwm`` messages, default ``LOSSLESS_HWM``) is
    full; it answers their end-of-stream marker (see ``LosslessPublisher.flush``) as it reads.
    """

    policy = "lossless"

    def _make_socket(self, ctx: zmq.Context) -> zmq.Socket:
        # XSUB, not SUB: it can answer a publisher's end-of-stream marker
        sock = ctx.socket(zmq.XSUB)
        sock.rcvhwm = LOSSLESS_HWM if self._hwm is None else self._hwm
        sock.sndhwm = 1000
        sock.send(shm.token_subscription(self._shm_token))  # first: named before it is sent to
        sock.send(b"\x01")
        return sock

    def _recv(self) -> list | None:
        while True:
            frames = super()._recv()
            if frames is None or not (len(frames) == 1 and frames[0].buffer[: len(EOS)] == EOS):
                return frames
            try:
                self.socket.send(EOS_ACK + frames[0].bytes[len(EOS) :], zmq.NOBLOCK)
            except zmq.ZMQError:
                pass

    def check_sequence(self, msg: Message) -> None:
        src, seq = msg.header.source, msg.header.seq
        last = self._last_seq.get(src)
        self._last_seq[src] = seq
        if last is None:
            return
        if seq > last + 1:
            n = seq - last - 1
            self.gaps += 1
            self.lost += n
            self.log.warning(
                "%s: gap on %s from %s: %d message(s) missing (seq %d -> %d)",
                self.node,
                self.topic,
                src,
                n,
                last,
                seq,
            )
        elif seq <= last:
            self.log.info(
                "%s: %s restarted its sequence on %s (%d -> %d)",
                self.node,
                src,
                self.topic,
                last,
                seq,
            )


class LatestSubscriber(Subscriber):
    """``latest``: the newest message of each publisher.

    Delivered: the newest message when it is taken (SUB with ``ZMQ_CONFLATE``: its queue
    holds one whole message), unpacked from the one frame it travels in, once: the
    publisher's repeat of a message already taken (the same source, seq and send time) is
    dropped here.
    Dropped: every older message not taken yet (by policy: not counted as gaps).
    Blocks: nothing; its publishers never wait for it.
    """

    policy = "latest"

    def _make_socket(self, ctx: zmq.Context) -> zmq.Socket:
        self._taken: dict[Any, tuple] = {}  # source -> (seq, mono_ns) of its last message taken
        sock = ctx.socket(zmq.SUB)
        sock.conflate = 1
        sock.setsockopt(zmq.SUBSCRIBE, b"")
        return sock

    def take(self) -> list | None:
        frames = self._recv()
        if frames is None:
            return None
        try:
            inner = unpack_frames(frames[0])
        except DecodeError as e:
            self.received += 1
            return [b"", memoryview(str(e).encode())]  # decode() will report it as bad
        h = peek_header(inner[0]) if inner else {}
        key = (h.get("seq"), h.get("mono_ns"))
        if isinstance(key[0], int) and self._taken.get(h.get("source")) == key:
            return None  # LatestPublisher's repeat of the message taken last
        self._taken[h.get("source")] = key
        self.received += 1
        return inner


class WorkSubscriber(Subscriber):
    """``work``: a replica; receives the messages handed to it, one at a time per publisher.

    Delivered: a share of the messages, each one to this replica only: it asks each publisher
    for one (a credit) whenever it is idle (``want``, which the event loop and ``recv_frames``
    call) and is given at most that many.
    Dropped: only what it holds when it is killed; ``close`` tells its publishers it leaves,
    so they hand it nothing more.
    Blocks: nothing; a publisher with no free replica waits.
    """

    policy = "work"

    def _make_socket(self, ctx: zmq.Context) -> zmq.Socket:
        self._owed = 0  # credits to send: one per publisher, again after each message taken
        self._credit = CREDIT + self._shm_token + shm.struct_pid()  # names this reader
        sock = ctx.socket(zmq.DEALER)
        sock.rcvhwm = sock.sndhwm = WORK_QUEUE
        return sock

    def _joined(self) -> None:
        self._owed += 1  # one credit for the new publisher (DEALER sends round robin)

    def want(self) -> None:
        while self._owed > 0:
            try:
                self.socket.send(self._credit, zmq.NOBLOCK)
            except zmq.Again:
                return
            self._owed -= 1

    def _recv(self) -> list | None:
        frames = super()._recv()
        if frames is not None:
            self._owed += 1  # ask for the next one once idle
        return frames

    def _release_copies(self) -> int:
        return len(self.connected)  # a DEALER sends to one publisher in turn

    def _close_socket(self) -> None:
        if not self.connected:
            self.socket.close(0)
            return
        try:
            for _ in self.connected:
                self.socket.send(BYE, zmq.NOBLOCK)
        except zmq.ZMQError:
            pass
        self.socket.close(200)


SUBSCRIBERS: dict[str, type[Subscriber]] = {
    "lossless": LosslessSubscriber,
    "latest": LatestSubscriber,
    "work": WorkSubscriber,
}


__all__ = [
    "Publisher",
    "Subscriber",
    "LosslessPublisher",
    "LatestPublisher",
    "WorkPublisher",
    "LosslessSubscriber",
    "LatestSubscriber",
    "WorkSubscriber",
    "TransportError",
    "DecodeError",
    "is_loopback",
]
