"""Publishers and subscribers of topics, with an explicit delivery policy per topic.

Policies (``registry.POLICIES``):

- ``lossless``: XPUB with ``ZMQ_XPUB_NODROP``; when a subscriber's queue is full the sender
  waits (throttled), nothing is dropped. Before each send the publisher also waits until every
  live subscriber registered in the run directory (and, before the first send, the number the
  launcher expects) has connected, so that a message is not lost to a slow joiner.
- ``latest``: PUB to SUB, both with ``ZMQ_CONFLATE``: each queue keeps only the newest
  message, so the subscriber always gets the newest one and the last one sent arrives. CONFLATE holds whole single-frame messages, so a latest
  message travels packed in one frame (``messages.pack_frames``, one copy at the sender).
  Drops are the policy, not a fault.
- ``work``: ROUTER/DEALER with credits, lossless and load-balanced: a replica asks for a
  message when it is idle (its event loop polls) and the publisher hands each message to a
  replica that asked, so a busy replica is never handed more work; the publisher waits while
  no replica is free. ``flush`` waits until each replica has taken what it was given.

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
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import zmq

from messages import DecodeError, Message, decode, encode, pack_frames, unpack_frames

from . import registry, shm

log = logging.getLogger("regolab.transport")

LOSSLESS_HWM = 8  # messages per pipe and side; 8 x 6 MiB frames is already 48 MiB
LATEST_HWM = 4
WORK_HWM = 1
EOS = b"\xc1EOS"  # 0xc1 never starts a msgpack value: cannot be a message header
EOS_ACK = b"\x02ACK"
CREDIT = b"\x01C"  # work: a replica asks for one message (+ its shared-memory token and pid)
BYE = b"\x00B"  # work: a replica leaves
RELEASE_BATCH = 4  # shared-memory releases sent together while busy (each send costs ~0.1 ms)
SHM_WAIT_S = 0.05  # how long a send waits for a shared-memory segment before it goes inline
JOIN_WAIT_S = 10.0  # how long a lossless send waits for a registered subscriber to connect
_counter = itertools.count()
_auth_lock = threading.Lock()
_flush_registered = False
_authenticators: dict[int, Any] = {}


class TransportError(RuntimeError):
    """A topic cannot be published or subscribed as configured; the text says why."""


def context() -> zmq.Context:
    ctx = zmq.Context.instance()
    global _flush_registered
    if not _flush_registered:
        _flush_registered = True
        atexit.register(_flush_at_exit)
    return ctx


def _flush_at_exit() -> None:
    """Deliver what lossless sockets still queue before the process ends: without this the
    ZeroMQ I/O thread dies with the interpreter and the last messages of a run are lost.
    Each socket keeps its own linger (10 s lossless, 0 latest), so this is bounded."""
    ctx = zmq.Context.instance()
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


class Publisher:
    """Publishes messages on one topic.

    ``Publisher(run_dir, topic, policy=None, node="", bind=None, keys=None, insecure=False,
    expect=0, hwm=None)``: ``policy`` defaults to the launch file's for the topic, else
    ``lossless``; ``expect`` subscribers must connect before the first send (the launcher
    sets it from the launch file). ``send(type, fields=, arrays=, sim_time=, frame_id=)``
    returns the sequence number; ``send_frames(frames)`` republishes encoded frames as they are.
    """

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
        if not isinstance(topic, str) or not topic or topic.startswith("/"):
            raise TransportError(f"bad topic name {topic!r}")
        self.run_dir = registry.resolve_run_dir(run_dir)
        self.topic = topic
        self.policy = _check_policy(
            policy or registry.topic_policy(self.run_dir, topic) or "lossless", topic
        )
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
        self._token = os.urandom(8)
        self.before_send = None  # the node's hook: a node that sends is up (see Node.output)
        self._acks = 0
        self._stop = stop_event or threading.Event()
        ctx = context()
        self._credits: collections.deque = collections.deque()
        self._given: dict[bytes, int] = {}  # work: replica -> messages not yet taken
        if self.policy == "work":
            sock = ctx.socket(zmq.ROUTER)
            sock.router_mandatory = 1  # a replica gone: an error, not a silent drop
            hwm = 1000 if hwm is None else hwm
        elif self.policy == "lossless":
            sock = ctx.socket(zmq.XPUB)
            sock.setsockopt(zmq.XPUB_VERBOSER, 1)  # every (un)subscription: count the subscribers
            sock.setsockopt(zmq.XPUB_NODROP, 1)
            hwm = LOSSLESS_HWM if hwm is None else hwm
        else:
            # CONFLATE (PUB, not XPUB, supports it): the queue to each subscriber holds the newest
            # message only, so the last one sent is never the one dropped
            sock = ctx.socket(zmq.PUB)
            sock.conflate = 1
            hwm = 1
            self._monitor = sock.get_monitor_socket(zmq.EVENT_ACCEPTED | zmq.EVENT_DISCONNECTED)
        sock.sndhwm = hwm
        sock.rcvhwm = 1000
        sock.linger = 60_000 if self.policy != "latest" else 0  # close() flushes this long
        sock.sndtimeo = 100  # blocking sends wake up to check for stop and new subscribers
        server_key = None
        if bind is None:
            bind = registry.ipc_endpoint(self.run_dir, f"{topic}.{os.getpid()}.{next(_counter)}")
        if not is_loopback(bind):
            if keys:
                server_key = _serve_curve(sock, Path(keys))
            elif not insecure:
                sock.close(0)
                raise TransportError(
                    f"topic {topic!r}: refusing to bind {bind} (not loopback) without CURVE keys; "
                    f"give keys (regolab keys DIR) or set insecure = true"
                )
        try:
            sock.bind(bind)
        except zmq.ZMQError as e:
            sock.close(0)
            raise TransportError(f"topic {topic!r}: cannot bind {bind}: {e}") from None
        self.endpoint = sock.getsockopt_string(zmq.LAST_ENDPOINT).replace("0.0.0.0", "127.0.0.1")
        self.socket = sock
        self._reg = (
            Path(self.run_dir)
            / "topics"
            / registry.escape(topic)
            / f"{os.getpid()}-{next(_counter)}.json"
        )
        self._server_key = server_key
        self._work_tokens: dict[bytes, bytes] = {}  # work: replica -> its shared-memory token
        self.pool = None
        shm_dir = shm.shm_dir()
        if self.endpoint.startswith("ipc://") and self.policy != "latest" and shm_dir is not None:
            self.pool = shm.SegmentPool(shm_dir, shm.segment_prefix(self.run_dir))
        self._register()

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
        if self.policy == "latest":
            from zmq.utils.monitor import recv_monitor_message

            while self._monitor.poll(0):
                ev = recv_monitor_message(self._monitor)["event"]
                self._n_subs += (
                    1 if ev == zmq.EVENT_ACCEPTED else -1 if ev == zmq.EVENT_DISCONNECTED else 0
                )
            return
        if self.policy == "work":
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
        if self.policy == "work":
            return True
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
            self.socket.poll(50, zmq.POLLIN)
        return False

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
        if self.policy == "lossless":
            self.wait_for_subscribers()
            self._expect = 0  # the launcher's count is a start-up barrier only
        elif self.policy == "latest":
            self._drain_subscriptions()
            frames = [pack_frames(frames)]
        if self.policy == "work":
            self._send_work(frames)
            return
        wire = self.pool.put(frames, wait=self._wait_for_release) if self.pool is not None else None
        while True:
            try:
                self.socket.send_multipart(wire or frames, copy=False)
                break
            except zmq.Again:
                # queue full (lossless: a slow subscriber throttles us; work: no free replica)
                if self._stop.is_set():
                    if wire:
                        self.pool.undo(wire)
                    raise TransportError(
                        f"topic {self.topic!r}: stopped while waiting to send"
                    ) from None
                if self.policy != "work":
                    self._drain_subscriptions()
                # wait for room instead of spinning: on 2 cores a spinning sender takes the
                # CPU the subscriber needs to empty its queue
                self.socket.poll(5, zmq.POLLOUT)
        self.seq += 1
        self.sent += 1
        self.bytes += sum(
            len(f) if isinstance(f, (bytes, memoryview)) else getattr(f, "nbytes", 0)
            for f in frames
        )

    def free_replicas(self) -> int:
        """Work topics: the replicas that asked for a message and have none; while it is
        above 0 a ``send`` hands its message over at once instead of waiting. A producer
        that must keep taking its own inputs (a scheduler) sends only then."""
        if self.policy != "work":
            raise TransportError(
                f"topic {self.topic!r}: free_replicas is for work topics, not {self.policy}"
            )
        self._drain_subscriptions()
        return len({c for c in self._credits if c in self._given})

    def _send_work(self, frames: list) -> None:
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
                    if wire:
                        self.pool.undo(wire)
                    if e.errno != zmq.EHOSTUNREACH:
                        raise
                    self._given.pop(ident, None)  # that replica is gone: the next one
                    self._reader_left(ident)
                    continue
                self._given[ident] += 1
                self.seq += 1
                self.sent += 1
                self.bytes += sum(
                    len(f) if isinstance(f, (bytes, memoryview)) else getattr(f, "nbytes", 0)
                    for f in frames
                )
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

    def _wait_for_release(self) -> None:
        """Every shared-memory segment is taken: take in subscriber messages (releases among
        them) for up to ``SHM_WAIT_S``, or until one segment came back."""
        released = self.pool.released
        deadline = time.monotonic() + SHM_WAIT_S
        while self.pool.released == released and not self._stop.is_set():
            left = deadline - time.monotonic()
            if left <= 0:
                return
            self.socket.poll(max(1, int(left * 1000)), zmq.POLLIN)
            self._drain_subscriptions()

    def _reader_left(self, ident: bytes) -> None:
        token = self._work_tokens.pop(ident, None)
        if token is not None and self.pool is not None:
            self.pool.reader_left(token)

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
        """Wait until every connected subscriber has taken every message sent so far.

        Needed before a lossless publisher goes away: ZeroMQ drops what a subscriber has not
        yet taken from its socket when the connection closes. Sends an end-of-stream marker
        (never shown to applications) and waits for each subscriber's acknowledgement."""
        if self.socket.closed or self.policy == "latest":
            return True
        if self.policy == "work":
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

    def close(self, linger: int | None = None) -> None:
        """Unregister and close; a lossless topic is flushed first (``linger`` ms, default 60 s)."""
        registry.remove(self._reg)
        if self.socket.closed:
            return
        if self.policy == "latest":
            self.socket.disable_monitor()
            self._monitor.close(0)
        if linger is None:
            linger = self.socket.linger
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


class Subscriber:
    """Receives the messages of one topic from all of its publishers, found in the run dir.

    ``Subscriber(run_dir, topic, policy=None, node="", endpoint=None, keys=None,
    server_key=None, hwm=None)``; ``recv(timeout=None)`` -> ``messages.Message`` or None on
    timeout (raises ``messages.DecodeError`` for a bad message); ``recv_frames`` gives the raw
    frames. New publishers are picked up by ``refresh()``, which ``recv`` calls at most every
    0.25 s. Sequence gaps of lossless topics are logged on ``log`` and counted in ``gaps``.
    """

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
        self.run_dir = registry.resolve_run_dir(run_dir)
        self.topic = topic
        self.node = node or f"pid{os.getpid()}"
        self.log = logger or log
        known = policy or registry.topic_policy(self.run_dir, topic)
        # unknown yet (no publisher, no launch file): lossless until the first publisher says
        self._policy_known = known is not None
        self.policy = known or "lossless"
        _check_policy(self.policy, topic)
        self.keys = Path(keys) if keys else None
        self.server_key = server_key
        self._hwm = hwm
        self._shm_token = os.urandom(8)
        self._shm = shm.SegmentReader(self._shm_token)
        self._credit = CREDIT + self._shm_token + shm.struct_pid()  # work: names this reader
        self.socket = self._make_socket()
        self.replaced = False  # set when the socket was re-made (event loops re-poll)
        self.connected: dict[str, str] = {}  # endpoint -> policy
        self.keep_frames = False
        self.received = 0
        self.gaps = 0
        self.lost = 0
        self.started = time.monotonic()
        self._last_seq: dict[str, int] = {}
        self._refreshed = 0.0
        self._reg = None
        if endpoint:
            self._connect(endpoint, self.policy, server_key)
        if register:
            self._reg = (
                Path(self.run_dir)
                / "subs"
                / registry.escape(topic)
                / f"{os.getpid()}-{next(_counter)}.json"
            )
            registry.write_json(
                self._reg,
                {"topic": topic, "node": self.node, "pid": os.getpid(), "policy": self.policy},
            )
        self.refresh()

    def _make_socket(self) -> zmq.Socket:
        ctx, hwm = context(), self._hwm
        self._owed = 0
        self._mech = None
        if self.policy == "work":
            sock = ctx.socket(zmq.DEALER)
            sock.rcvhwm = sock.sndhwm = 1000
        elif self.policy == "latest":
            sock = ctx.socket(zmq.SUB)
            sock.conflate = 1
            sock.setsockopt(zmq.SUBSCRIBE, b"")
        else:
            # XSUB, not SUB: it can answer a publisher's end-of-stream marker (see flush)
            sock = ctx.socket(zmq.XSUB)
            sock.rcvhwm = (
                (LATEST_HWM if self.policy == "latest" else LOSSLESS_HWM) if hwm is None else hwm
            )
            sock.sndhwm = 1000
            sock.send(shm.token_subscription(self._shm_token))  # first: named before it is sent to
            sock.send(b"\x01")
        sock.linger = 0
        return sock

    def _connect(self, endpoint: str, policy: str, server_key: str | None) -> None:
        if (
            policy != self.policy
            and not self._policy_known
            and not self.connected
            and policy in registry.POLICIES
        ):
            self.policy = policy
            self.socket.close(0)
            self.socket = self._make_socket()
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
        if curve and self._mech is None:
            _client_curve(self.socket, self.keys, server_key)
        self._mech = mech
        self.socket.connect(endpoint)
        self.connected[endpoint] = policy
        if self.policy == "work":
            self._owed += 1  # one credit for the new publisher (DEALER sends round robin)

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
        while self._owed > 0:
            try:
                self.socket.send(self._credit, zmq.NOBLOCK)
            except zmq.Again:
                return
            self._owed -= 1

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
        while True:
            try:
                frames = self.socket.recv_multipart(zmq.NOBLOCK, copy=False)
            except zmq.Again:
                return None
            if len(frames) == 1 and frames[0].buffer[: len(EOS)] == EOS:
                try:
                    self.socket.send(EOS_ACK + frames[0].bytes[len(EOS) :], zmq.NOBLOCK)
                except zmq.ZMQError:
                    pass
                continue
            return frames

    def send_releases(self) -> None:
        """Tell the publishers which shared-memory segments this process no longer reads."""
        if not self._shm.queue:
            return
        for msg in self._shm.releases():
            # XSUB sends upstream messages to every publisher; a DEALER to one in turn
            for _ in range(len(self.connected) if self.policy == "work" else 1):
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
        if self.policy == "work":
            self._owed += 1
        self.received += 1
        if frames[0].buffer[: len(shm.SHM_MARK)] == shm.SHM_MARK:
            return self._shm.open(frames)
        if self.policy == "latest":
            try:
                frames = unpack_frames(frames[0])
            except DecodeError as e:
                frames = [b"", memoryview(str(e).encode())]  # decode() will report it as bad
        return frames

    def decode(self, frames: list, keep_frames: bool = False) -> Message:
        msg = decode(frames, keep_frames=keep_frames)
        self.check_sequence(msg)
        return msg

    def check_sequence(self, msg: Message) -> None:
        src, seq = msg.header.source, msg.header.seq
        last = self._last_seq.get(src)
        self._last_seq[src] = seq
        if last is None or self.policy != "lossless":  # latest drops by design, work shares out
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
        if self.policy == "work" and self.connected:
            try:
                for _ in self.connected:
                    self.socket.send(BYE, zmq.NOBLOCK)
            except zmq.ZMQError:
                pass
            self.socket.close(200)
        else:
            self.socket.close(0)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


__all__ = ["Publisher", "Subscriber", "TransportError", "DecodeError", "is_loopback"]
