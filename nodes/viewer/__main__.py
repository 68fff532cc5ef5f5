"""The live viewer: the chain's topics on Foxglove's WebSocket protocol (foxglove-sdk's
server), for Foxglove and Lichtblick (``ws://HOST:PORT``; the README says how to open it).

Inputs: any topics (port ``show``, a list in the launch file); each message becomes the
views of ``nodes.viewer.views`` (images shrunk to ``max_px``, no Bayer mosaic). Guarantee:
the viewer never holds the chain back. Every message is taken from its queue as it arrives
and shrunk at once (its shared memory goes back to the sender); images, grids and transforms
wait in a latest-only slot per viewer channel (per child frame on ``/tf``) and the slots go
out every ``period_s``, so a burst costs one image per channel; the JSON of events goes out
as it comes. A slow WebSocket client loses its oldest messages in the server's backlog
(``backlog``), never the chain's. A client that subscribes to a channel of images, grids or
transforms gets its last message 0.2 s and 1 s later (``Latched``): what came before it
connected (the DEM of a pass, the last station's images, the frame tree), and the first
message of a new channel, which goes out before anyone can have subscribed to it. The frame
tree's channel and each camera's image and calibration channels (from the rig, when its
calibration is there at the start) are made before the server starts; a channel made later
(the events' JSON, the DEM grids, the lander's image) is advertised twice more in its first
seconds (``Channels``), because a channel made while a client is connected can be refused
to it.
``${run_dir}/viewer/<name>.json`` gives the address (``{"host", "port", "url"}``), with
``port = 0`` the one the system chose.
"""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path
from typing import Any

from nodes.runtime.params import Param

PARAMS = {
    "host": Param(str, "127.0.0.1", "0.0.0.0 (or the lab network's address) opens it to the lab"),
    "port": Param(int, 8765, "0: any free port (written to ${run_dir}/viewer/<name>.json)"),
    "max_px": Param(int, 512, "images shrunk to this longer side (0: full size)", unit="px"),
    "period_s": Param(float, 0.1, "latest-only slots sent this often", unit="s"),
    "calibration": Param(
        str, "", "the rig's calibration.json: camera calibrations for the image panels"
    ),
    "backlog": Param(
        int, 64, "messages buffered per WebSocket client before the oldest is dropped"
    ),
}


def _split_due(entries: list, now: float) -> tuple[list, list]:
    """(what is due, the entries still pending) of ``entries`` (monotonic s, item) at
    ``now``: the items in their order, and the (s, item) pairs not yet due."""
    return [x for at, x in entries if at <= now], [(at, x) for at, x in entries if at > now]


class LatestSlots:
    """Latest-only views per (viewer topic, key): ``put`` replaces what a slot held, ``take``
    empties them all, in the order the slots were first filled."""

    def __init__(self):
        self._slots: dict[tuple[str, str], object] = {}
        self.replaced = 0

    def put(self, key: tuple[str, str], item) -> None:
        if key in self._slots:
            self.replaced += 1
        self._slots[key] = item

    def take(self) -> list:
        out, self._slots = list(self._slots.values()), {}
        return out


class Latched:
    """The last view sent on each latest-only viewer channel (per key: on ``/tf`` the child
    frames), sent again ``AGAIN_AFTER_S`` after a client subscribes to the channel.
    ``on_subscribe`` runs on the server's thread and only marks the channel; ``due`` (the
    node's loop) gives what to send again. Not at once, and twice: foxglove-sdk has called
    ``on_subscribe`` before joining the client to the channel (its PR #533 says so), so a
    message logged from the callback, or too soon after it, could miss that client. The
    clients subscribed before get the message again: a viewer shows the newest of a channel,
    and the copy has the same log time. The transforms
    of ``/tf`` go out as one message (protobuf appends a repeated field's elements when
    messages are concatenated), so a frame tree of hundreds of poses costs one backlog slot."""

    AGAIN_AFTER_S = (0.2, 1.0)

    def __init__(self):
        self._last: dict[int, tuple[Any, dict]] = {}  # channel id -> (channel, key -> (view, ns))
        self._due: list[tuple[float, int]] = []  # (monotonic s, channel id)
        self._lock = threading.Lock()

    def sent(self, channel, v, ns: int) -> None:
        with self._lock:
            self._last.setdefault(channel.id(), (channel, {}))[1][v.key] = (v, ns)

    def moved(self, old, new) -> None:
        """``old`` was closed and ``new`` made for its topic: the last views go with it."""
        with self._lock:
            last = self._last.pop(old.id(), None)
            if last is not None:
                self._last[new.id()] = (new, last[1])
            self._due = [(at, i) for at, i in self._due if i != old.id()]

    def on_subscribe(self, client, channel) -> None:
        now = time.monotonic()
        with self._lock:
            self._due.extend((now + s, channel.id) for s in self.AGAIN_AFTER_S)

    def due(self, now: float) -> list[tuple[Any, bytes, int]]:
        """(channel, data, log time ns) to send again at monotonic time ``now``."""
        with self._lock:
            due_ids, self._due = _split_due(self._due, now)
            if not due_ids:
                return []
            due = set(due_ids)
            last = [(ch, list(vs.values())) for i, (ch, vs) in self._last.items() if i in due]
        out = []
        for ch, vs in last:
            if len(vs) > 1 and vs[0][0].schema == "foxglove.FrameTransforms":
                out.append((ch, b"".join(v.data for v, _ in vs), max(ns for _, ns in vs)))
            else:
                out.extend((ch, v.data, ns) for v, ns in vs)
        return out


class Channels:
    """The viewer's channels by (topic, schema). Guarantee: a channel made after ``serving()``
    is closed and made anew ``READVERTISE_S`` after it was first made (each time a new
    advertisement, a new channel id), so that a client whose subscribe was refused gets
    another advertisement to subscribe to. foxglove-sdk 0.30 advertises a channel to a
    connected client before adding it to that client's map (``ConnectedClient::
    advertise_channels``), and a subscribe handled in between gets "Unknown channel ID" (a
    status message); a client that subscribes once per advertisement, as Foxglove and
    Lichtblick do, never gets that channel. Each advertisement is refused to a client or
    not on its own (how often: README, the live view), so two more make a lost channel rare,
    not impossible. Channels made before the server starts are advertised to each
    client before its messages are read: never refused. ``renew`` (the node's loop) does
    the closing and making; what ``Latched`` holds for a channel moves to the new one."""

    READVERTISE_S = (1.0, 3.0)

    def __init__(self, make, latched: Latched):
        self._make = make  # (topic, schema, encoding) -> foxglove.Channel
        self._latched = latched
        self._by_key: dict[tuple[str, str], Any] = {}
        self._due: list[tuple[float, tuple[str, str, str]]] = []  # (monotonic s, key)
        self._serving = False
        self.renewed = 0

    def serving(self) -> None:
        """The server runs: channels made from now on are advertised again."""
        self._serving = True

    def get(self, topic: str, schema: str, encoding: str):
        """The channel of (topic, schema), made at the first call."""
        ch = self._by_key.get((topic, schema))
        if ch is None:
            ch = self._by_key[(topic, schema)] = self._make(topic, schema, encoding)
            if self._serving:
                now = time.monotonic()
                self._due.extend((now + s, (topic, schema, encoding)) for s in self.READVERTISE_S)
        return ch

    def renew(self, now: float) -> None:
        """Close and make anew the channels due at monotonic time ``now``."""
        due, self._due = _split_due(self._due, now)
        for topic, schema, encoding in due:
            old = self._by_key[(topic, schema)]
            old.close()
            new = self._by_key[(topic, schema)] = self._make(topic, schema, encoding)
            self._latched.moved(old, new)
            self.renewed += 1


def refresh(channels: Channels, latched: Latched, now: float) -> None:
    """The timer's channel work at monotonic time ``now``: the channels due made anew, then
    what ``latched`` has due sent again (on the new channels)."""
    channels.renew(now)
    for ch, data, ns in latched.due(now):
        ch.log(data, log_time=ns)


def make_channel(topic: str, schema: str, encoding: str):
    """A foxglove.Channel of a viewer topic with its schema (``views.schema_data``)."""
    import foxglove

    from nodes.viewer.views import schema_data

    enc, data = schema_data(schema, encoding)
    return foxglove.Channel(
        topic,
        schema=foxglove.Schema(name=schema, encoding=enc, data=data),
        message_encoding=encoding,
    )


def main(argv=None) -> int:
    import foxglove
    from foxglove.websocket import ServerListener

    from nodes.runtime import Node, registry
    from nodes.viewer.views import JSON, views
    from nodes.viewer.views import live_channels as views_live_channels

    node = Node("viewer", PARAMS, argv)
    p = node.params
    latched = Latched()
    channels = Channels(make_channel, latched)

    def load_rig():
        """The rig of ``calibration``, or None (and no further try) when it cannot be read."""
        from nodes.lib.calibration import CalibrationError, load_calibration

        try:
            return load_calibration(p["calibration"])
        except CalibrationError as e:
            node.log.warning("no camera calibrations: %s", e)
            p["calibration"] = ""
            return None

    # else at the first camera frame: the calibration may be written after the viewer starts
    rig = load_rig() if p["calibration"] and Path(p["calibration"]).is_file() else None
    # made before the server starts: every client gets these when it connects (``Channels``)
    for key in views_live_channels(rig.names if rig is not None else []):
        channels.get(*key)

    class Listener(ServerListener):
        def on_subscribe(self, client, channel) -> None:
            latched.on_subscribe(client, channel)

    try:
        server = foxglove.start_server(
            name=f"regolab {node.name}",
            host=p["host"],
            port=p["port"],
            message_backlog_size=max(1, p["backlog"]),
            server_listener=Listener(),
        )
    except Exception as e:  # the port is taken, the address is not this host's
        node.log.error("cannot serve the viewer on %s:%s: %s", p["host"], p["port"], e)
        return 2
    channels.serving()
    where = {"host": p["host"], "port": server.port, "url": f"ws://{p['host']}:{server.port}"}
    registry.write_json(Path(node.run_dir) / "viewer" / f"{registry.escape(node.name)}.json", where)
    node.log.info("Foxglove WebSocket on %s (open it in Foxglove or Lichtblick)", where["url"])
    slots = LatestSlots()
    sent = 0

    def send(v, ns, latch=False):
        nonlocal sent
        ch = channels.get(v.topic, v.schema, v.encoding)
        ch.log(v.data, log_time=ns)
        sent += 1
        if latch:
            latched.sent(ch, v, ns)

    node.timer("publish", p["period_s"])
    node.ready()
    try:
        for ev in node.events():
            if ev.kind == "timer":
                refresh(channels, latched, time.monotonic())
                for v, ns in slots.take():
                    send(v, ns, latch=True)
                continue
            if ev.kind != "input":
                continue
            if ev.msg.type == "camera_frame" and rig is None and p["calibration"]:
                rig = load_rig()
            now = time.time_ns()
            try:
                vs = views(ev.msg, ev.topic, now, rig, max_px=p["max_px"], bayer=False)
            except Exception as e:  # a message this viewer cannot show must not end it
                node.log.warning(
                    "cannot show %s on %s: %s: %s", ev.msg.type, ev.topic, type(e).__name__, e
                )
                continue
            for v in vs:
                if v.encoding == JSON:
                    send(v, now)
                else:
                    slots.put((v.topic, v.key), (v, now))  # cam0's transforms do not replace cam1's
    finally:
        node.log.info(
            "sent %d viewer message(s); %d replaced by newer ones before they went out; "
            "%d channel advertisement(s) renewed; %.1f s CPU",
            sent,
            slots.replaced,
            channels.renewed,
            time.process_time(),
        )
        server.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
