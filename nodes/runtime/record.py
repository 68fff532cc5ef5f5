"""Records: topics to MCAP and back (``regolab record``, ``regolab play``, or this module as a
node in a launch file: ``module = "nodes.runtime.record"``, params ``path`` and ``topics``).

Each MCAP channel is one topic (metadata: ``policy``); each MCAP message holds the message's
ZeroMQ frames exactly as received (``message_encoding = "regolab-frames"``, the layout of
``messages.pack_frames``), so a replay is byte-identical to the live stream.
Chunks are closed at least every ``chunk_s`` seconds and the file is flushed after each, so a
recorder killed with SIGKILL leaves a file readable up to its last complete chunk
(``read_messages`` reads such a file).

Beside the raw channels a record can carry view channels: ``views`` names a module whose
``RecordViews(view_options, log)`` turns a message into views (``of(msg, topic, log_ns)``, each
with ``topic``, ``schema``, ``encoding``, ``data``) and gives each schema's bytes
(``schema_data(schema, encoding)``); the application's, ``nodes.viewer.views``, writes them in
Foxglove's well-known schemas or as JSON (launch/pel_scan.toml). They are time-stamped like
their raw message; replay reads only the raw channels.

Replay (``play``, ``regolab play``, or this module as a node with ``mode = "play"``): every
message goes out on its recorded topic with its recorded frames (source, sequence numbers,
time stamps), so a subscriber cannot tell it from live. The clock starts only once every
played topic has its subscribers (a node: those the launch file wires to its outputs), and
the record's order across topics is kept at the subscribers: before a message on another
topic than the previous one, the player waits until that topic's subscribers have taken
what it sent (a scan's ``done`` event cannot overtake its last frames, whatever the rate).
As a node, ``copy_from`` names an acquisition's out dir whose folders named in ``copy`` are
copied into ``out`` before the node says ready: the files a live run writes before the nodes
that read them start (launch/reprocess.toml copies ``setup`` and ``truth``).
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, cast

from mcap.exceptions import McapError
from mcap.records import Channel
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from messages import pack_frames, unpack_frames

from . import registry
from .params import Param

ENCODING = "regolab-frames"
MODES = ("record", "play")
PARAMS = {
    "mode": Param(str, "record", "record topics to an MCAP file, or play one", choices=MODES),
    "path": Param(
        str,
        "",
        "record: the .mcap file to write; play: the one to read (a bare name: in copy_from)",
    ),
    "topics": Param(
        list, [], "record: topics to record; empty: every topic, also those that appear later"
    ),
    "chunk_s": Param(
        float, 1.0, "record: close a chunk at least this often (what a SIGKILL can lose)", unit="s"
    ),
    "rate": Param(
        float, 1.0, "play: x the recorded timing; 0 = as fast as the subscribers take it"
    ),
    "copy_from": Param(str, "", "play: an acquisition's out dir, whose folders `copy` go into out"),
    "copy": Param(list, [], "play: the folders of copy_from to copy (those it has; one at least)"),
    "out": Param(str, "", "play: the run's out dir (with copy_from)"),
    "flush_s": Param(
        float, 600.0, "play: how long to wait for subscribers to take a message", unit="s"
    ),
    "exit_when_done": Param(
        bool, True, "play: exit 0 once all is taken; false: stay up until stopped"
    ),
    "views": Param(str, "", 'record: the module of the view channels\' RecordViews; "": none'),
    "view_options": Param(
        dict, {}, "record: RecordViews' options (nodes.viewer.views: calibration)"
    ),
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
        self._view_channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._chunk_s = chunk_s
        self._last_chunk = time.monotonic()
        self.count = 0
        self.bytes = 0

    def add(
        self, topic: str, frames: list, policy: str = "lossless", publish_ns: int | None = None
    ) -> int:
        """Record one message's frames on the raw channel ``topic``; returns its log time (ns)."""
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding=ENCODING, schema_id=0, metadata={"policy": policy}
            )
            self._seq[topic] = 0
        data = pack_frames(frames)
        now = time.time_ns()
        self._writer.add_message(
            ch,
            log_time=now,
            data=data,
            publish_time=publish_ns or now,
            sequence=self._seq[topic] & 0xFFFFFFFF,
        )
        self._seq[topic] += 1
        self.count += 1
        self.bytes += len(data)
        self.maybe_close_chunk()
        return now

    def add_view(self, view, log_ns: int, schema_data) -> None:
        """Record a view (``topic``, ``schema``, ``encoding``, ``data``) on its view channel;
        its schema, ``schema_data(schema, encoding) -> (schema encoding, bytes)``, is
        registered once."""
        key = f"{view.topic}\0{view.schema}"
        ch = self._view_channels.get(key)
        if ch is None:
            sid = self._schemas.get(view.schema)
            if sid is None:
                enc, data = schema_data(view.schema, view.encoding)
                sid = self._schemas[view.schema] = self._writer.register_schema(
                    view.schema, enc, data
                )
            ch = self._view_channels[key] = self._writer.register_channel(
                topic=view.topic, message_encoding=view.encoding, schema_id=sid
            )
            self._seq[key] = 0
        self._writer.add_message(
            ch,
            log_time=log_ns,
            data=view.data,
            publish_time=log_ns,
            sequence=self._seq[key] & 0xFFFFFFFF,
        )
        self._seq[key] += 1
        self.bytes += len(view.data)

    def maybe_close_chunk(self, force: bool = False) -> None:
        if force or time.monotonic() - self._last_chunk >= self._chunk_s:
            # mcap has no public "close the chunk now"
            cast(Any, self._writer)._Writer__finalize_chunk()
            self._file.flush()
            self._last_chunk = time.monotonic()

    def add_metadata(self, name: str, data: dict) -> None:
        self._writer.add_metadata(name, {k: str(v) for k, v in data.items()})

    def close(self) -> None:
        """Finish the record and rename it; on a failed write (a full disk) the partial file
        is removed, so that only complete files remain, and the error is raised."""
        if self._file.closed:
            return
        try:
            self._writer.finish()
            self._file.close()
            os.replace(self.part, self.path)
        except OSError:
            self.abort()
            raise

    def abort(self) -> None:
        """The record cannot be completed: close and remove the partial file."""
        try:
            self._file.close()
        except OSError:
            pass
        self.part.unlink(missing_ok=True)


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
            return  # the file ends in the middle of a record: what came before is whole


def record_topics(path: str | os.PathLike) -> dict[str, str]:
    """Topic -> policy of the regolab channels of a record, in order of first appearance
    (from the summary; a file without one, cut short, is read through)."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except (McapError, EOFError, ValueError, OSError):
        summary = None
    if summary is not None and summary.channels:
        return {
            ch.topic: ch.metadata.get("policy", "lossless")
            for _, ch in sorted(summary.channels.items())
            if ch.message_encoding == ENCODING
        }
    out: dict[str, str] = {}
    for topic, _, _, meta in read_messages(path):
        out.setdefault(topic, meta.get("policy", "lossless"))
    return out


def replay(
    path: str | os.PathLike,
    pubs: dict,
    rate: float = 1.0,
    flush_s: float = 600.0,
    log=print,
    stopped=lambda: False,
    on_start=None,
) -> int:
    """Send the messages of ``path`` whose topic has a publisher in ``pubs`` (topic ->
    Publisher): first wait for every publisher's subscribers, then send in record order with
    the record's timing (``rate`` x, 0 = no waiting), each topic flushed before a message on
    another one. Returns the number of messages sent."""
    for pub in pubs.values():
        if pub.policy == "lossless" and not pub.wait_for_subscribers():
            return 0  # stopped while waiting
    if on_start is not None:
        on_start()
    t0_rec, t0 = 0, None  # the first message's log time (ns) and when it went (monotonic s)
    last = None
    n = 0
    for topic, log_ns, frames, _ in read_messages(path):
        if stopped():
            break
        pub = pubs.get(topic)
        if pub is None:
            continue
        if last is not None and last is not pub and last.policy != "latest":
            if not last.flush(flush_s):
                log(
                    f"the subscribers of {last.topic} did not take its messages within "
                    f"{flush_s:.0f} s; going on (the order across topics may not hold)"
                )
        if rate > 0:
            if t0 is None:
                t0_rec, t0 = log_ns, time.monotonic()
            wait = (log_ns - t0_rec) / 1e9 / rate - (time.monotonic() - t0)
            if wait > 0:
                time.sleep(wait)
        pub.send_frames(frames)
        last = pub
        n += 1
    return n


def play(
    path: str | os.PathLike,
    run_dir=None,
    rate: float = 1.0,
    topics: list[str] | None = None,
    log=print,
) -> int:
    """Republish a record on its topics with its timing (``rate`` x; 0 = as fast as the
    subscribers take it). The frames go out as recorded: downstream cannot tell a replay."""
    from .transport import Publisher

    run_dir = registry.resolve_run_dir(run_dir, discover=True)
    pubs: dict[str, Publisher] = {}
    n = 0
    try:
        for topic, policy in record_topics(path).items():
            if not topics or topic in topics:
                pubs[topic] = Publisher(run_dir, topic, policy, node="play")
        n = replay(path, pubs, rate, log=log)
    finally:
        for pub in pubs.values():
            pub.close()
    log(f"played {n} message(s) on {len(pubs)} topic(s) from {path}")
    return n


def copy_folders(src: str | os.PathLike, out: str | os.PathLike, names: list[str]) -> list[str]:
    """Copy the folders ``names`` of ``src`` that it has into ``out`` (each written beside and
    renamed, so a reader never sees half a folder); returns what was copied. An error when
    ``src`` has none of them."""
    import shutil

    src, out = Path(src), Path(out)
    present = [name for name in names if (src / name).is_dir()]
    if not present:
        raise FileNotFoundError(f"{src}: none of the folders {', '.join(names)} to copy")
    for name in present:
        if (src / name).resolve() == (out / name).resolve():
            continue
        tmp = out / f".{name}.part"
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(src / name, tmp)
        shutil.rmtree(out / name, ignore_errors=True)
        os.replace(tmp, out / name)
    return present


def play_main(node) -> int:
    """The player node: copy the acquisition's folders, then replay the record on the topics
    wired to its outputs (the launcher's expected subscribers hold the first message back)."""
    p = node.params
    path = p["path"]
    if path and p["copy_from"] and Path(path).name == path:
        path = str(Path(p["copy_from"]) / path)
    if not path or not Path(path).is_file():
        node.log.error("no record to play: path=%r (a file, or a file name in copy_from)", path)
        return 2
    if p["copy_from"]:
        if not p["out"] or not p["copy"]:
            node.log.error("copy_from needs out (where to copy) and copy (the folders to copy)")
            return 2
        Path(p["out"]).mkdir(parents=True, exist_ok=True)
        try:
            copied = copy_folders(p["copy_from"], p["out"], [str(n) for n in p["copy"]])
        except OSError as e:
            node.log.error("cannot copy from %s: %s", p["copy_from"], e)
            return 2
        node.log.info("copied %s from %s to %s", " and ".join(copied), p["copy_from"], p["out"])
    recorded = record_topics(path)
    wired = dict(node._output_topics)  # port -> topic, from the launch file
    ports = {t: port for port, t in wired.items()} if wired else {t: t for t in recorded}
    missing = [t for t in ports if t not in recorded]
    if missing:
        node.log.error("%s has no topic(s) %s (it has %s)", path, missing, ", ".join(recorded))
        return 2
    if not wired:
        node._output_topics.update({t: t for t in recorded})
    pubs = {t: node.output(port) for t, port in ports.items()}
    node.ready()
    skipped = [t for t in recorded if t not in pubs]
    node.log.info(
        "playing %s at rate %s on %s%s",
        path,
        p["rate"] or "max",
        ", ".join(pubs),
        f" (not wired, not played: {', '.join(skipped)})" if skipped else "",
    )
    t0 = time.monotonic()
    started = []

    def on_start():
        started.append(time.monotonic())
        node.log.info("every subscriber connected after %.1f s: playing", started[0] - t0)

    try:
        n = replay(
            path,
            pubs,
            p["rate"],
            p["flush_s"],
            log=node.log.warning,
            stopped=lambda: node.stopping,
            on_start=on_start,
        )
    except Exception as e:  # a stop while blocked in a send (TransportError)
        if node.stopping:
            node.log.info("stopped while playing: %s", e)
            return 0
        raise
    for pub in pubs.values():  # the end of the record: everything taken before we go
        pub.flush(p["flush_s"])
    node.log.info(
        "played %d message(s) from %s in %.1f s, all taken",
        n,
        path,
        time.monotonic() - (started[0] if started else t0),
    )
    if not p["exit_when_done"]:
        # up until the run ends: as a required node, only a failure of the player ends it
        for _ in node.events():
            pass
    return 0


def load_views(module: str, options: dict, log):
    """The ``RecordViews(options, log)`` of ``module``; ``ValueError`` naming what is missing."""
    import importlib

    try:
        return importlib.import_module(module).RecordViews(options, log)
    except (ImportError, AttributeError, ValueError) as e:
        raise ValueError(f"views {module!r}: {type(e).__name__}: {e}") from None


def main(argv=None) -> int:
    from .node import Node

    node = Node("record", PARAMS, argv)
    p = node.params
    if p["mode"] == "play":
        try:
            return play_main(node)
        finally:
            node.close()
    if p["mode"] != "record" or not p["path"]:
        node.log.error(
            "mode=%r path=%r: record needs path (the .mcap to write); modes: record, play",
            p["mode"],
            p["path"],
        )
        return 2
    try:
        viewer = load_views(p["views"], p["view_options"], node.log) if p["views"] else None
    except ValueError as e:
        node.log.error("%s", e)
        return 2
    rec = McapRecorder(p["path"], p["chunk_s"])
    wanted = list(p["topics"])
    subscribed: set[str] = set()

    def subscribe_new():
        for t in wanted or registry.topics(node.run_dir):
            if t not in subscribed:
                subscribed.add(t)
                if (node._policy.get(t) or registry.topic_policy(node.run_dir, t)) == "work":
                    # a recorder on a work topic would take jobs from the replicas
                    node.log.warning(
                        "not recording %s: a work topic (record its results instead)", t
                    )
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
                frames = cast(list, ev.msg.frames)  # kept: subscribed with keep_frames
                now = rec.add(ev.topic, frames, node.input_policy(ev.topic), ev.msg.header.mono_ns)
                if viewer is not None:
                    for v in viewer.of(ev.msg, ev.topic, now):
                        rec.add_view(v, now, viewer.schema_data)
    except OSError as e:
        node.log.error("cannot write %s: %s (the record is dropped)", rec.part, e)
        rec.abort()
        return 1
    finally:
        status = _finish(node, rec) if not rec._file.closed else 1
    return status


def _finish(node, rec: McapRecorder) -> int:
    """Close the record of a recorder that stops, with the gaps it saw; 1 when it cannot."""
    gaps = {s["topic"]: s["lost"] for s in node.input_stats() if s["lost"]}
    try:
        if gaps:
            node.log.warning("gaps while recording (messages lost): %s", gaps)
            rec.add_metadata("regolab.gaps", gaps)
        rec.close()
    except OSError as e:
        node.log.error("cannot write %s: %s (the record is dropped)", rec.part, e)
        rec.abort()
        return 1
    node.log.info("wrote %d message(s), %.1f MB to %s", rec.count, rec.bytes / 1e6, rec.path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
