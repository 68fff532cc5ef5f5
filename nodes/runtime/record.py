"""Records: topics to MCAP and back (``regolab record``, ``regolab play``, or this module as a
node in a launch file: ``module = "nodes.runtime.record"``, params ``path`` and ``topics``).

Each MCAP channel is one topic (metadata: ``policy``); each MCAP message holds the message's
ZeroMQ frames exactly as received (``message_encoding = "regolab-frames"``, the layout of
``messages.pack_frames``), so a replay is byte-identical to the live stream.
Chunks are closed at least every ``chunk_s`` seconds and the file is flushed after each, so a
recorder killed with SIGKILL leaves a file readable up to its last complete chunk
(``read_messages`` reads such a file).
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Iterator

from mcap.exceptions import McapError
from mcap.stream_reader import StreamReader
from mcap.records import Channel, Message as McapMessage
from mcap.writer import CompressionType, Writer

from messages import pack_frames, unpack_frames

from . import registry

ENCODING = "regolab-frames"
PARAMS = {
    "path": (str, None),      # the .mcap file to write
    "topics": (list, []),     # topics to record; empty: every topic, also those that appear later
    "chunk_s": (float, 1.0),  # close a chunk at least this often (what a SIGKILL can lose)
}


class McapRecorder:
    """Writes (topic, frames) to an MCAP file, written to ``path.part`` and renamed on close."""

    def __init__(self, path: str | os.PathLike, chunk_s: float = 1.0):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.part = self.path.with_name(self.path.name + ".part")
        self._file = open(self.part, "wb")
        self._writer = Writer(self._file, chunk_size=1 << 20, compression=CompressionType.NONE)
        self._writer.start(profile="regolab", library="regolab runtime")
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._chunk_s = chunk_s
        self._last_chunk = time.monotonic()
        self.count = 0
        self.bytes = 0

    def add(self, topic: str, frames: list, policy: str = "lossless", publish_ns: int | None = None) -> None:
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding=ENCODING, schema_id=0, metadata={"policy": policy})
            self._seq[topic] = 0
        data = pack_frames(frames)
        now = time.time_ns()
        self._writer.add_message(ch, log_time=now, data=data, publish_time=publish_ns or now,
                                 sequence=self._seq[topic] & 0xFFFFFFFF)
        self._seq[topic] += 1
        self.count += 1
        self.bytes += len(data)
        self.maybe_close_chunk()

    def maybe_close_chunk(self, force: bool = False) -> None:
        if force or time.monotonic() - self._last_chunk >= self._chunk_s:
            self._writer._Writer__finalize_chunk()   # mcap has no public "close the chunk now"
            self._file.flush()
            self._last_chunk = time.monotonic()

    def add_metadata(self, name: str, data: dict) -> None:
        self._writer.add_metadata(name, {k: str(v) for k, v in data.items()})

    def close(self) -> None:
        if self._file.closed:
            return
        self._writer.finish()
        self._file.close()
        os.replace(self.part, self.path)


def read_messages(path: str | os.PathLike) -> Iterator[tuple[str, int, list[memoryview], dict]]:
    """(topic, log_time_ns, frames, channel metadata) of each message, in file order. Reads a
    complete file or one cut short (a killed recorder's ``.part``) up to its last whole chunk."""
    channels: dict[int, Channel] = {}
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, skip_magic=False).records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, McapMessage):
                    ch = channels.get(rec.channel_id)
                    if ch is None or ch.message_encoding != ENCODING:
                        continue
                    yield ch.topic, rec.log_time, unpack_frames(rec.data), dict(ch.metadata)
        except (McapError, EOFError, ValueError):
            return            # the file ends in the middle of a record: what came before is whole


def play(path: str | os.PathLike, run_dir=None, rate: float = 1.0, topics: list[str] | None = None,
         log=print) -> int:
    """Republish a record on its topics with its timing (``rate`` x; 0 = as fast as the
    subscribers take it). The frames go out as recorded: downstream cannot tell a replay."""
    from .transport import Publisher
    run_dir = registry.resolve_run_dir(run_dir, discover=True)
    pubs: dict[str, Publisher] = {}
    t0_rec = t0 = None
    n = 0
    try:
        for topic, log_ns, frames, meta in read_messages(path):
            if topics and topic not in topics:
                continue
            if rate > 0:
                if t0 is None:
                    t0_rec, t0 = log_ns, time.monotonic()
                wait = (log_ns - t0_rec) / 1e9 / rate - (time.monotonic() - t0)
                if wait > 0:
                    time.sleep(wait)
            pub = pubs.get(topic)
            if pub is None:
                pub = pubs[topic] = Publisher(run_dir, topic, meta.get("policy"), node="play")
            pub.send_frames(frames)
            n += 1
    finally:
        for pub in pubs.values():
            pub.close()
    log(f"played {n} message(s) on {len(pubs)} topic(s) from {path}")
    return n


def main(argv=None) -> int:
    from .node import Node
    node = Node("record", PARAMS, argv)
    p = node.params
    rec = McapRecorder(p["path"], p["chunk_s"])
    wanted = list(p["topics"])
    subscribed: set[str] = set()

    def subscribe_new():
        for t in (wanted or registry.topics(node.run_dir)):
            if t not in subscribed:
                subscribed.add(t)
                if (node._policy.get(t) or registry.topic_policy(node.run_dir, t)) == "work":
                    # a recorder on a work topic would take jobs from the replicas
                    node.log.warning("not recording %s: a work topic (record its results instead)", t)
                    continue
                node.subscribe("record", t, keep_frames=True)

    subscribe_new()
    node.timer("chunk", min(p["chunk_s"], 0.5))
    node.ready()
    node.log.info("recording %s to %s", ", ".join(wanted) or "every topic", rec.path)
    try:
        for ev in node.events():
            if ev.kind == "timer":
                rec.maybe_close_chunk()
                if not wanted:
                    subscribe_new()
            elif ev.kind == "input":
                rec.add(ev.topic, ev.msg.frames, node.input_policy(ev.topic), ev.msg.header.mono_ns)
    finally:
        gaps = {s["topic"]: s["lost"] for s in node.input_stats() if s["lost"]}
        if gaps:
            node.log.warning("gaps while recording (messages lost): %s", gaps)
            rec.add_metadata("regolab.gaps", gaps)
        rec.close()
        node.log.info("wrote %d message(s), %.1f MB to %s", rec.count, rec.bytes / 1e6, rec.path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
