"""A Foxglove WebSocket client (protocol foxglove.sdk.v1) for the tests: subscribes to
topics by name and decodes each message with the schema the server advertised (protobuf
from its FileDescriptorSet, JSON as JSON), as Foxglove and Lichtblick do."""

from __future__ import annotations

import base64
import json
import struct
import threading
import time

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.message import Message
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect
from websockets.typing import Subprotocol

SUBPROTOCOL = Subprotocol(
    "foxglove.sdk.v1"
)  # foxglove-sdk 0.30 refuses the older foxglove.websocket.v1
MESSAGE_DATA = 0x01


def protobuf_class(schema_name: str, schema_b64: str) -> type[Message]:
    """The message class of ``schema_name`` built from a base64 FileDescriptorSet."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(schema_b64))
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


class FoxgloveClient:
    """Connects to ``url``; ``collect(topics, until, timeout)`` subscribes to the topics as
    they are advertised and returns {topic: [decoded message, ...]} once ``until(got)`` holds
    or after ``timeout`` s."""

    def __init__(self, url: str, open_timeout: float = 10.0):
        self.ws = connect(
            url, subprotocols=[SUBPROTOCOL], max_size=None, open_timeout=open_timeout
        ).__enter__()
        self.channels: dict[int, dict] = {}
        self.server_info: dict | None = None
        self.closed: str | None = None  # why the connection ended, when it did
        self.log_times: dict[str, list[int]] = {}  # per topic, the messages' log times (ns)
        self.status: list[dict] = []  # the server's status messages (a refused subscribe, ...)
        self.advertised: list[list[tuple[int, str]]] = []  # (id, topic) of each advertise

    def collect(
        self, topics: list[str], until, timeout: float, refused: int = 0
    ) -> dict[str, list]:
        """``refused``: this many first advertisements of each topic are not subscribed to, as
        if the server had refused the subscribe (foxglove-sdk's race, ``nodes.viewer``)."""
        subs: dict[int, tuple[str, type[Message] | None]] = {}
        passed: dict[str, int] = {}
        got: dict[str, list] = {t: [] for t in topics}
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not until(got):
            try:
                raw = self.ws.recv(timeout=min(1.0, max(0.01, deadline - time.monotonic())))
            except TimeoutError:
                continue
            except ConnectionClosed as e:  # the run ended: what came is what there is
                self.closed = repr(e)
                break
            if isinstance(raw, str):
                d = json.loads(raw)
                if d.get("op") == "serverInfo":
                    self.server_info = d
                elif d.get("op") == "status":
                    self.status.append(d)
                elif d.get("op") == "advertise":
                    new = []
                    self.advertised.append([(c["id"], c["topic"]) for c in d["channels"]])
                    for ch in d["channels"]:
                        self.channels[ch["id"]] = ch
                        if ch["topic"] in topics and passed.get(ch["topic"], 0) < refused:
                            passed[ch["topic"]] = passed.get(ch["topic"], 0) + 1
                        elif ch["topic"] in topics:
                            sid = len(subs) + 1
                            dec = (
                                protobuf_class(ch["schemaName"], ch["schema"])
                                if ch["encoding"] == "protobuf"
                                else None
                            )
                            subs[sid] = (ch["topic"], dec)
                            new.append({"id": sid, "channelId": ch["id"]})
                    if new:
                        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                continue
            if raw[0] != MESSAGE_DATA:
                continue
            sid, log_ns = struct.unpack_from("<IQ", raw, 1)
            topic, dec = subs[sid]
            self.log_times.setdefault(topic, []).append(log_ns)
            payload = raw[13:]
            got[topic].append(json.loads(payload) if dec is None else dec.FromString(payload))
        return got

    def subscribe_all(self, stop: threading.Event, timeout: float = 300.0) -> int:
        """Subscribe to every channel advertised until ``stop`` is set (or ``timeout`` s),
        reading and dropping what comes meanwhile, then read no further: a client that stalls
        from then on. Returns how many channels."""
        deadline, n = time.monotonic() + timeout, 0
        while not stop.is_set() and time.monotonic() < deadline:
            try:
                raw = self.ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except ConnectionClosed:
                break
            if isinstance(raw, str) and json.loads(raw).get("op") == "advertise":
                chans = json.loads(raw)["channels"]
                subs = [{"id": 1000 + n + i, "channelId": c["id"]} for i, c in enumerate(chans)]
                self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                n += len(subs)
        return n

    def close(self) -> None:
        self.ws.__exit__(None, None, None)
