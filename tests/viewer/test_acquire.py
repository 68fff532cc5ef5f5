"""launch/acquire.toml at the small scale with the live viewer on: a Foxglove WebSocket client
decodes frames and the frame tree while the scan runs; afterwards the mcap reader with its
protobuf decoder decodes every view channel of the record, a decoded image is the frame
that was sent, and `regolab play` still replays the raw channels byte for byte."""

from __future__ import annotations

import json
import subprocess
import threading
import time

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from messages import decode, pack_frames
from nodes.lib.calibration import load_calibration
from nodes.runtime import Subscriber, registry
from nodes.runtime.record import read_messages

from ..e2e.runs import REGOLAB, ROOT, Run, free_port
from .foxglove_client import FoxgloveClient

MAX_PX = 200
# the module's acquisition runs in the first test's set-up
pytestmark = pytest.mark.timeout(600)


def late_client(url: str) -> dict:
    """What a client that connects now gets: the last image (one logged before it
    connected) and the frame tree."""
    late_ns = time.time_ns()
    late = FoxgloveClient(url)
    try:
        got = late.collect(
            ["/camera/cam0/gray", "/tf"],
            until=lambda g: (
                {"beam", "cam0", "cam1"}
                <= {t.child_frame_id for ft in g["/tf"] for t in ft.transforms}
                and any(t < late_ns for t in late.log_times.get("/camera/cam0/gray", []))
            ),
            timeout=30,
        )
        return {"connected_ns": late_ns, "got": got, "log_ns": late.log_times}
    finally:
        late.close()


@pytest.fixture(scope="module")
def acquired(tmp_path_factory):
    out = tmp_path_factory.mktemp("acq")
    run = Run(
        "launch/acquire.toml",
        out / ".run",
        f"out={out}",
        f"can_port={free_port()}",
        "viewer=true",
        f"viewer_port={free_port()}",
        f"viewer_max_px={MAX_PX}",
    )
    live, info = {}, None
    try:
        where = out / ".run" / "viewer" / "viewer.json"
        t0 = time.monotonic()
        while not where.exists() and time.monotonic() - t0 < 120 and run.proc.poll() is None:
            time.sleep(0.1)
        info = registry.read_json(where)
        assert info, "the viewer wrote no address; last lines:\n" + run.tail()
        # two clients from the start: one reads everything until it has what it checks, the
        # other subscribes to every channel as it is advertised and, once the first is done,
        # reads nothing more while the run goes on (the viewer drops for it, the chain goes on)
        cli, stalled = FoxgloveClient(info["url"]), FoxgloveClient(info["url"])
        done, n_stalled = threading.Event(), []
        th = threading.Thread(
            target=lambda: n_stalled.append(stalled.subscribe_all(done)), daemon=True
        )
        th.start()
        try:
            live = cli.collect(
                [
                    "/camera/cam0/gray",
                    "/camera/cam0/gray/calibration",
                    "/tf",
                    "/motion/axis_state/axis_state",
                ],
                until=lambda g: (
                    # two images of the scan, not one and its latched copy (the same log time)
                    len(set(cli.log_times.get("/camera/cam0/gray", []))) >= 2
                    and g["/tf"]
                    and g["/camera/cam0/gray/calibration"]
                    and any(t.child_frame_id == "cam0" for ft in g["/tf"] for t in ft.transforms)
                ),
                timeout=120,
            )
        finally:
            done.set()
            th.join(10)
            cli.close()
        live["stalled channels"] = n_stalled[0] if n_stalled else 0
        live["closed"] = cli.closed
        live["status"] = cli.status
        live["log_ns"] = cli.log_times
        live["advertised"] = cli.advertised
        # a client that connects mid-scan gets the last image and the frame tree at once
        live["late"] = None if cli.closed else late_client(info["url"])
        rc = run.wait(300)
        stalled.close()
    finally:
        run.kill()
    return out, run, rc, live, info


def test_a_websocket_client_decodes_frames_and_the_beam_while_the_scan_runs(acquired):
    out, run, rc, live, info = acquired
    assert rc == 0, run.tail()
    assert info["host"] == "127.0.0.1"
    assert live["stalled channels"] >= 4  # a stalled client on every channel: the run still ended 0
    imgs = live["/camera/cam0/gray"]
    # two images of the scan, not one and its latched copy; else what each channel brought,
    # and the server's status messages (a subscribe it refused: README, "the live view")
    shown = {
        k: len(v) if isinstance(v, list) and k not in ("status", "advertised") else v
        for k, v in live.items()
        if k != "log_ns"
    }
    assert len(set(live["log_ns"].get("/camera/cam0/gray", []))) >= 2, repr(shown)
    late = live["late"]
    # the late client gets an image sent before it connected: the viewer's last one again
    assert any(t < late["connected_ns"] for t in late["log_ns"].get("/camera/cam0/gray", [])), (
        late["connected_ns"],
        late["log_ns"],
    )
    late_tf = {t.child_frame_id for ft in late["got"]["/tf"] for t in ft.transforms}
    assert {"beam", "cam0", "cam1"} <= late_tf, late_tf
    rig = load_calibration(out / "setup" / "calibration.json")
    half = rig.camera("cam0").half()
    for img in imgs:
        # shrunk to the viewer's size, and a picture (the sand), not an empty buffer
        assert max(img.width, img.height) == MAX_PX and img.encoding == "mono8"
        a = np.frombuffer(img.data, np.uint8).reshape(img.height, img.width)
        assert a.std() > 5
    cal = live["/camera/cam0/gray/calibration"][0]
    s = cal.width / half.width
    assert cal.K[0] == pytest.approx(half.K[0, 0] * s) and cal.width == MAX_PX
    pairs = {(t.parent_frame_id, t.child_frame_id) for ft in live["/tf"] for t in ft.transforms}
    assert ("bin", "beam") in pairs, pairs
    beam = [
        t.translation.x for ft in live["/tf"] for t in ft.transforms if t.child_frame_id == "beam"
    ]
    assert max(beam) - min(beam) > 0.05, beam  # the beam moving (homing, stations), m
    cams = [t for ft in live["/tf"] for t in ft.transforms if t.child_frame_id == "cam0"]
    C = rig.camera("cam0").C_beam
    for t in cams:  # where cam0 sits on the beam
        assert np.allclose([t.translation.x, t.translation.y, t.translation.z], C, atol=1e-9)


def test_every_view_channel_of_the_record_decodes(acquired):
    out, run, rc, _, _ = acquired
    assert rc == 0, run.tail()
    with open(out / "acquire.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        chans = summary.channels
        proto = sorted(c.topic for c in chans.values() if c.message_encoding == "protobuf")
        js = [c for c in chans.values() if c.message_encoding == "json"]
        assert {
            "/tf",
            "/camera/cam0/gray",
            "/camera/cam0/bayer",
            "/camera/cam0/gray/calibration",
            "/camera/cam1/gray",
        } <= set(proto), proto
        assert {c.topic for c in js} >= {
            "/motion/axis_state/axis_state",
            "/motion/events/scan_event",
            "/camera/events/scan_event",
        }
        counts = summary.statistics.channel_message_counts
        decoded = {}
        for schema, ch, _, m in reader.iter_decoded_messages(topics=proto):
            decoded.setdefault(ch.topic, []).append(m)
            assert schema.name == m.DESCRIPTOR.full_name
        for c in chans.values():
            if c.message_encoding == "protobuf":
                assert len(decoded.get(c.topic, [])) == counts[c.id] > 0, c.topic
        # the JSON channels: every message has its schema's required fields
        schemas = summary.schemas
        for _schema, ch, m in reader.iter_messages(topics=[c.topic for c in js]):
            body = json.loads(m.data)
            assert set(json.loads(schemas[ch.schema_id].data)["required"]) <= set(body), ch.topic
    assert decoded["/camera/cam0/bayer"][0].encoding == "bayer_rggb8"
    tf = {(t.parent_frame_id, t.child_frame_id) for ft in decoded["/tf"] for t in ft.transforms}
    assert {("bin", "beam"), ("beam", "cam0"), ("beam", "cam1")} <= tf


def test_a_decoded_image_is_the_frame_that_was_sent(acquired):
    out, run, rc, _, _ = acquired
    assert rc == 0, run.tail()
    raw = {}
    for topic, log_ns, frames, _ in read_messages(out / "acquire.mcap"):
        if topic == "camera/frames":
            m = decode(frames)
            raw[(log_ns, m.camera)] = m
    assert len(raw) >= 10
    n = 0
    with open(out / "acquire.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, ch, rec, img in reader.iter_decoded_messages(
            topics=["/camera/cam0/gray", "/camera/cam1/bayer"]
        ):
            cam, kind = ch.topic.split("/")[2:4]
            m = raw[(rec.log_time, cam)]  # the view shares its raw message's log time
            a = np.frombuffer(img.data, m.arrays[kind].dtype).reshape(img.height, img.width)
            assert np.array_equal(a, m.arrays[kind]), ch.topic
            n += 1
    assert n == len(raw)  # 5 stations x (cam0 gray + cam1 bayer)


def test_play_still_replays_the_raw_channels_byte_for_byte(acquired, tmp_path):
    out, run, rc, _, _ = acquired
    assert rc == 0, run.tail()
    with open(out / "acquire.mcap", "rb") as f:
        recorded = [m.data for _, _, m in make_reader(f).iter_messages(topics=["camera/frames"])]
    assert len(recorded) == 10
    rd = tmp_path / "run"
    sub = Subscriber(rd, "camera/frames", "lossless", node="check")
    try:
        play = subprocess.Popen(
            [REGOLAB, "--run-dir", str(rd), "play", str(out / "acquire.mcap"), "--rate", "0"],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        got = []
        t0 = time.monotonic()
        # until the player is done: it ends by waiting for this subscriber to take everything
        while play.poll() is None and time.monotonic() - t0 < 120:
            fr = sub.recv_frames(timeout=0.2)
            if fr is not None:
                got.append(
                    pack_frames(fr)
                )  # the frames as a subscriber has them, packed as recorded
        outp = play.communicate(timeout=10)[0]
        assert play.returncode == 0, outp
    finally:
        sub.close()
    assert got == recorded
