"""Request/reply services: a ROUTER per service in the node, a DEALER per client.

A request is a ``service_request`` message (``body``: the caller's dict), the reply a
``service_reply`` (``ok``, ``error``, ``body``). Endpoints are ipc:// sockets registered in
``services/<name>.json`` of the run directory.
"""

from __future__ import annotations

import itertools
import os
import time
from collections.abc import Callable
from pathlib import Path

import zmq

from messages import DecodeError, decode, encode

from . import registry
from .transport import context

_ids = itertools.count(1)


class ServiceError(RuntimeError):
    """A service is not there, did not answer in time, or answered with an error."""


class ServiceServer:
    def __init__(self, run_dir: Path, name: str, node: str, handler: Callable | None):
        if any(o.get("pid") == os.getpid() for o in registry.service_servers(run_dir, name)):
            raise ServiceError(f"service {name!r} is already served by this process")
        self.name = name
        self.node = node
        self.handler = handler
        sock = context().socket(zmq.ROUTER)
        sock.linger = 1000
        sock.sndhwm = sock.rcvhwm = 100
        sock.router_mandatory = False
        self.endpoint = registry.ipc_endpoint(run_dir, f"srv-{name}.{os.getpid()}")
        sock.bind(self.endpoint)
        self.socket = sock
        self._reg = Path(run_dir) / "services" / registry.escape(name) / f"{os.getpid()}.json"
        registry.write_json(
            self._reg,
            {"service": name, "endpoint": self.endpoint, "node": node, "pid": os.getpid()},
        )

    def receive(self):
        """(identity, request Message) of a queued request, (None, None) if none or bad."""
        try:
            frames = self.socket.recv_multipart(zmq.NOBLOCK, copy=False)
        except zmq.Again:
            return None, None
        ident, rest = frames[0], frames[1:]
        try:
            msg = decode(rest)
        except DecodeError as e:
            self.reply(ident, None, error=f"bad request: {e}")
            return None, None
        if msg.type != "service_request":
            self.reply(ident, None, error=f"bad request: type {msg.type}, expected service_request")
            return None, None
        return ident, msg

    def reply(self, ident, request, body: dict | None = None, error: str | None = None) -> None:
        rid = request.fields["request_id"] if request is not None else -1
        frames = encode(
            "service_reply",
            {
                "service": self.name,
                "request_id": rid,
                "ok": error is None,
                "error": error or "",
                "body": body or {},
            },
            source=self.node,
        )
        self.socket.send_multipart([ident, *frames], copy=False)

    def handle(self, ident, request) -> None:
        try:
            if self.handler is None:
                raise TypeError(f"service {self.name!r} has no handler")
            body = self.handler(request.fields["body"])
            if body is not None and not isinstance(body, dict):
                raise TypeError(f"handler returned {type(body).__name__}, expected dict or None")
            self.reply(ident, request, body)
        except Exception as e:  # the error goes back to the caller; the node goes on
            self.reply(ident, request, error=f"{type(e).__name__}: {e}")

    def close(self) -> None:
        registry.remove(self._reg)
        self.socket.close()


class ServiceClient:
    def __init__(self, run_dir: Path, name: str, source: str = ""):
        self.run_dir = Path(run_dir)
        self.name = name
        self.source = source or f"pid{os.getpid()}"
        self.socket: zmq.Socket | None = None
        self.endpoint = None
        self.connected: set[str] = set()  # the endpoints self.socket is connected to

    def _ensure(self, deadline: float) -> zmq.Socket:
        """The socket, connected to every server of the service (waits for one)."""
        while True:
            entries = registry.service_servers(self.run_dir, self.name)
            if entries:
                break
            if time.monotonic() > deadline:
                raise ServiceError(f"service {self.name!r} not found in {self.run_dir}")
            time.sleep(0.05)
        if self.socket is None:
            self.socket = context().socket(zmq.DEALER)
            self.socket.linger = 0
            self.connected = set()
        for e in entries:  # DEALER shares the calls out over the servers (replicas)
            if e["endpoint"] not in self.connected:
                self.socket.connect(e["endpoint"])
                self.connected.add(e["endpoint"])
        return self.socket

    def call(self, body: dict | None = None, timeout: float = 10.0) -> dict:
        deadline = time.monotonic() + timeout
        sock = self._ensure(deadline)
        rid = next(_ids)
        sock.send_multipart(
            encode(
                "service_request",
                {"service": self.name, "request_id": rid, "body": body or {}},
                source=self.source,
            ),
            copy=False,
        )
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or not sock.poll(int(left * 1000) + 1):
                # a late reply must not be taken for the next call's
                sock.close(0)
                self.socket = None
                raise ServiceError(f"service {self.name!r} did not answer within {timeout} s")
            try:
                msg = decode(sock.recv_multipart(copy=False))
            except DecodeError as e:
                raise ServiceError(f"service {self.name!r}: bad reply: {e}") from None
            if msg.type == "service_reply" and msg.fields["request_id"] == rid:
                if not msg.fields["ok"]:
                    raise ServiceError(f"service {self.name!r}: {msg.fields['error']}")
                return msg.fields["body"]

    def close(self) -> None:
        if self.socket is not None:
            self.socket.close(0)


def call(run_dir, service: str, body: dict | None = None, timeout: float = 10.0) -> dict:
    """Call ``service`` of the system in ``run_dir`` once; returns the reply body."""
    client = ServiceClient(registry.resolve_run_dir(run_dir, discover=True), service)
    try:
        return client.call(body, timeout)
    finally:
        client.close()
