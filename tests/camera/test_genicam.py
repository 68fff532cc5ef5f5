"""The genicam backend on Aravis against real fake GigE Vision cameras (arv-fake-gv-camera-0.8
processes on loopback addresses): opening by serial, triggered capture, pixel formats,
lost packets, and a camera unplugged mid-scan with the motion node and simulated drives."""

import itertools
import logging
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from nodes.camera.aravis import CameraError, CameraLost, GigeSettings, frame_id_newer, pixel_layout
from nodes.lib.cameras import CameraTimeout
from nodes.lib.debayer import half_gray8
from sim import fake_gige as fg

log = logging.getLogger("test")
# serials of this test process: a second test run at the same time has cameras of its own
RL = f"R{os.getpid() % 100000}-"
_REASON = fg.unavailable_reason()
needs_fakes = pytest.mark.skipif(
    bool(_REASON), reason=f"no fake GigE Vision cameras here: {_REASON}"
)
# one pytest worker at a time: a free camera address is the first one nobody binds yet, so
# two workers looking at once would both take it
pytestmark = pytest.mark.xdist_group("fake_gige")


def capture_whole(b, names, station, tries=3):
    """``b.capture_all`` again while it fails only with timeouts, as the camera node does: on
    a loaded machine the fake camera's UDP packets can be lost, and an incomplete frame is a
    timeout (the stream cannot resend)."""
    for _ in range(tries):
        shots, errors = b.capture_all(names, station)
        if not errors or not all(isinstance(e, CameraTimeout) for e in errors.values()):
            break
    return shots, errors


class Fakes:
    """Fake cameras started by a test, each on a free loopback address; killed at the end."""

    def __init__(self, tmp):
        self.tmp, self.procs, self.addr = tmp, {}, {}

    def start(self, serial: str, loss: int = 0, addr: str | None = None):
        addr = addr or fg.free_address(100)
        log_f = open(self.tmp / f"fake_{serial}.log", "a")
        self.procs[serial] = fg.start(addr, serial, loss, log=log_f)
        self.addr[serial] = addr
        return self.procs[serial]

    def kill(self, serial: str) -> None:
        p = self.procs.pop(serial)
        p.kill()
        p.wait(5)

    def close(self):
        for p in self.procs.values():
            p.kill()
            p.wait(5)


@pytest.fixture
def fakes(tmp_path):
    f = Fakes(tmp_path)
    yield f
    f.close()


def backend(serials, size=(640, 480), **kw):
    from nodes.camera.aravis import AravisBackend

    s = GigeSettings(**{"pixel_format": "Mono8", "packet_size": 8000, "start_timeout_s": 3.0, **kw})
    return AravisBackend(serials, {c: size for c in serials}, s, log)


def test_pixel_formats_and_frame_ids():
    assert pixel_layout("BayerGB8").pattern == "GBRG" and pixel_layout("BayerGB8").dtype == np.uint8
    assert pixel_layout("BayerBG12").pattern == "BGGR" and pixel_layout("BayerBG12").bits == 12
    assert pixel_layout("Mono16").pattern == "" and pixel_layout("Mono16").dtype == np.uint16
    for bad in ("RGB8", "Mono12Packed", "YUV422_8"):
        with pytest.raises(CameraError, match="not supported"):
            pixel_layout(bad)
    # 16-bit GigE Vision block ids wrap; a frame after the wrap is newer, an old one is not
    assert frame_id_newer(65401, None) and frame_id_newer(65402, 65401)
    assert frame_id_newer(1, 65535) and frame_id_newer(0, 65535) and not frame_id_newer(65535, 2)
    assert not frame_id_newer(7, 7) and frame_id_newer(2**40 + 1, 2**40)
    g = half_gray8(np.full((4, 6), 0x0FFF, np.uint16), bits=12)
    assert g.dtype == np.uint8 and (g == 255).all()
    assert (half_gray8(np.full((4, 6), 0x8000, np.uint16), bits=16) == 128).all()


@needs_fakes
def test_cameras_are_opened_by_serial_and_missing_or_extra_ones_named(fakes, caplog):
    for s in (f"{RL}A", f"{RL}B", f"{RL}C"):
        fakes.start(s)
    caplog.set_level(logging.WARNING, logger="test")
    b = backend({"cam0": f"{RL}B", "cam1": f"{RL}A"})
    try:
        shots, errors = capture_whole(b, ["cam0", "cam1"], 0)
        assert not errors
        assert shots["cam0"]["serial"] == f"{RL}B" and shots["cam1"]["serial"] == f"{RL}A"
        assert f"{RL}C" in caplog.text and "not in the calibration" in caplog.text
    finally:
        b.close()
    with pytest.raises(CameraError, match=rf"not found: cam1 \(serial {RL}NOPE\).*{RL}C"):
        backend({"cam0": f"{RL}A", "cam1": f"{RL}NOPE"}, start_timeout_s=0.5)
    with pytest.raises(CameraError, match="more than one camera"):
        backend({"cam0": f"{RL}A", "cam1": f"{RL}A"})


@needs_fakes
def test_each_frame_is_the_one_of_its_trigger_with_settings_read_back(fakes):
    fakes.start(f"{RL}T")
    b = backend({"cam0": f"{RL}T"}, exposure_us=20000.0, gain=1.0)
    try:
        ids = []
        for st in range(3):
            shots, errors = capture_whole(b, ["cam0"], st)
            s = shots["cam0"]
            assert not errors and s["exposure_us"] == 20000.0 and s["gain"] == 1.0
            assert s["pixel_format"] == "Mono8" and s["bayer_pattern"] == ""
            assert s["trigger_ns"] <= s["device_stamp_ns"] < s["trigger_ns"] + 5e9
            # the fake camera's ramp depends on the frame id: the pixels are that frame's
            np.testing.assert_array_equal(
                s["bayer"], fg.ramp_mono8(640, 480, s["device_frame_id"], 20000.0, 1.0)
            )
            ids.append(s["device_frame_id"])
        assert all(frame_id_newer(b2, a) for a, b2 in itertools.pairwise(ids))
        # a frame triggered behind the node's back waits in the stream: it must not be taken
        cam = b.cams["cam0"]
        cam.cam.software_trigger()
        time.sleep(0.5)
        shots, _ = b.capture_all(["cam0"], 3)
        assert shots["cam0"]["device_frame_id"] == ids[-1] + 2 and cam.counts["stale"] >= 1
        np.testing.assert_array_equal(
            shots["cam0"]["bayer"], fg.ramp_mono8(640, 480, ids[-1] + 2, 20000.0, 1.0)
        )
    finally:
        b.close()


@needs_fakes
def test_bayer_pattern_from_pixel_format_and_mono16(fakes):
    fakes.start(f"{RL}P")
    for pf, pattern, dtype in (("BayerGB8", "GBRG", np.uint8), ("Mono16", "", np.uint16)):
        b = backend({"cam0": f"{RL}P"}, pixel_format=pf)
        try:
            shots, errors = capture_whole(b, ["cam0"], 0)
            s = shots["cam0"]
            assert not errors and s["pixel_format"] == pf and s["bayer_pattern"] == pattern
            assert s["bayer"].dtype == dtype and s["bayer"].shape == (480, 640)
            if pf == "Mono16":  # the whole 16-bit ramp of that frame, and its top byte as gray
                ramp = fg.ramp_mono16(640, 480, s["device_frame_id"])
                np.testing.assert_array_equal(s["bayer"], ramp)
                gray = half_gray8(s["bayer"], s["bits"])
                expect = (ramp.reshape(240, 2, 320, 2).astype(int).sum(axis=(1, 3)) + 2) // 4 >> 8
                assert gray.dtype == np.uint8 and np.abs(gray.astype(int) - expect).max() <= 1
        finally:
            b.close()
    with pytest.raises(CameraError, match="'BayerXY8' not available"):
        backend({"cam0": f"{RL}P"}, pixel_format="BayerXY8")


@needs_fakes
def test_frames_across_the_16_bit_frame_id_wrap_and_trigger_sources(fakes):
    """The fake camera's block ids start near 65535 to find wrap bugs: 150 triggers cross it."""
    fakes.start(f"{RL}W")
    b = backend({"cam0": f"{RL}W"}, size=(64, 48))
    try:
        ids = []
        for st in range(150):
            shots, errors = capture_whole(b, ["cam0"], st)
            assert not errors, errors
            ids.append(shots["cam0"]["device_frame_id"])
            np.testing.assert_array_equal(shots["cam0"]["bayer"], fg.ramp_mono8(64, 48, ids[-1]))
        assert max(ids) == 65535 and min(ids) < 100 and len(set(ids)) == 150
        assert b.cams["cam0"].counts["stale"] == 0
        # power-cycled between two stations: it answers reads but streams to nobody
        fakes.kill(f"{RL}W")
        fakes.start(f"{RL}W", addr=fakes.addr[f"{RL}W"])
        _, errors = b.capture_all(["cam0"], 150)
        assert isinstance(errors["cam0"], CameraLost), errors
        assert b.reconnect("cam0") and not b.capture_all(["cam0"], 150)[1]
    finally:
        b.close()
    with pytest.raises(
        CameraError, match=r"trigger source 'line1' not available \(has \['Line0', 'Software'\]"
    ):
        backend({"cam0": f"{RL}W"}, trigger="line1")


@needs_fakes
def test_lost_packets_give_retried_frames_never_incomplete_ones(fakes):
    """-r 20: 2 % of the GVSP packets are lost; the fake camera cannot resend, so most frames
    arrive incomplete: those are triggered again, and every frame published is whole."""
    from nodes.camera.__main__ import capture_triggered

    fakes.start(f"{RL}LOSSY", loss=20)
    b = backend({"cam0": f"{RL}LOSSY"}, frame_timeout_s=1.0)
    try:
        for st in range(6):
            frames, err, lost = capture_triggered(b, ["cam0"], st, 20, log)
            assert not err and not lost, err
            s = frames[0][1]
            np.testing.assert_array_equal(s["bayer"], fg.ramp_mono8(640, 480, s["device_frame_id"]))
        assert b.cams["cam0"].counts["incomplete"] > 0, b.stats()
    finally:
        b.close()


def _camera_node(procs, cal, serials, *extra):
    return procs.node(
        "camera",
        "nodes.camera",
        "-p",
        "backend=genicam",
        "-p",
        f"calibration={cal}",
        "-p",
        "serials=" + __import__("json").dumps(serials),
        "-p",
        "pixel_format=Mono8",
        "-p",
        "packet_size=8000",
        "-p",
        "frame_timeout=3.0",
        "-p",
        "reconnect_period=0.5",
        *extra,
        "--input",
        "halted=motion/station_halted",
        "--output",
        "frames=camera/frames",
        "--output",
        "events=camera/events",
        "--policy",
        "motion/station_halted=lossless",
        "--policy",
        "camera/frames=lossless",
        "--policy",
        "camera/events=lossless",
    )


@needs_fakes
def test_a_camera_gone_for_good_ends_the_node_naming_it(fakes, tmp_path):
    from nodes.runtime import Publisher
    from sim.scenario import Scenario
    from tests.motion.mo_helpers import Collector, Procs, wait_for

    Scenario(3, 1, "small").write_setup(tmp_path)
    for s in (f"{RL}G0", f"{RL}G1"):
        fakes.start(s)
    procs = Procs(tmp_path)
    col = Collector(procs.run_dir, {"camera/events": "lossless", "camera/frames": "lossless"})
    halted = Publisher(procs.run_dir, "motion/station_halted", "lossless", node="test-motion")
    try:
        cam = _camera_node(
            procs,
            tmp_path / "setup" / "calibration.json",
            {"cam0": f"{RL}G0", "cam1": f"{RL}G1"},
            "-p",
            "camera_timeout=3",
        )
        assert wait_for(lambda: node_ready(procs.run_dir, "camera"), 60, 0.2), procs.log("camera")[
            -2000:
        ]
        fakes.kill(f"{RL}G1")
        halted.send(
            "station_halted",
            {
                "station": 0,
                "n_stations": 2,
                "x_plan": 0.1,
                "x_measured": [0.1, 0.1],
                "pass_id": "scan",
            },
        )
        assert wait_for(lambda: col.get("camera/events", "scan_event", event="fault"), 30, 0.1)
        fault = col.get("camera/events", "scan_event", event="fault")[0]
        assert f"serial {RL}G1" in fault.fields["detail"] and fault.fields["station"] == 0
        assert cam.wait(30) == 1
        assert f"{RL}G1" in procs.log("camera") and "giving up" in procs.log("camera")
        assert col.get("camera/frames") == []  # nothing of the failed station went out
    finally:
        halted.close(0)
        col.close()
        procs.close()


def _scan(procs, tmp_path, serials, stations, *camera_params):
    """Hub, two simulated drives, the camera node (genicam, resetting motion's faults) and
    the motion node scanning ``stations``; returns a Collector of the scan's topics."""
    from nodes.runtime import call
    from sim.scenario import Scenario
    from tests.motion.mo_helpers import FAST, Collector, wait_for

    Scenario(3, 1, "small").write_setup(tmp_path)
    topics = {
        "camera/frames": "lossless",
        "camera/events": "lossless",
        "motion/events": "lossless",
        "motion/station_halted": "lossless",
    }
    col = Collector(procs.run_dir, topics)
    try:
        procs.hub()
        procs.drive("drive_a", 1)
        procs.drive("drive_b", 2, phys_m=0.201)
        _camera_node(
            procs,
            tmp_path / "setup" / "calibration.json",
            serials,
            "-p",
            "motion=motion",
            *camera_params,
        )
        procs.node(
            "motion",
            "nodes.motion",
            "-p",
            f"channel={procs.channel}",
            *FAST,
            "-p",
            "heartbeat_timeout=1.5",  # a drive heartbeat lost under load is not tested here
            "--input",
            "camera_events=camera/events",
            "--output",
            "station_halted=motion/station_halted",
            "--output",
            "events=motion/events",
            *[a for t, pol in topics.items() for a in ("--policy", f"{t}={pol}")],
        )
        assert wait_for(
            lambda: _try(lambda: call(procs.run_dir, "motion/scan", {"stations": stations}, 5)),
            90,
            0.5,
        ), procs.log("motion")[-2000:] + procs.log("camera")[-2000:]
    except BaseException:
        col.close()
        procs.close()
        raise
    return col


@needs_fakes
def test_frames_that_never_complete_are_retried_a_few_times_then_the_beam_waits(fakes, tmp_path):
    """cam1 loses 30 % of its packets: no frame of it completes. The camera answers, so the
    node resets the motion fault and the station is halted at again, max_resumes times;
    then the fault stays for the operator and nothing of the station was published."""
    from nodes.runtime import call
    from tests.motion.mo_helpers import Procs, wait_for

    serials = {"cam0": f"{RL}R0", "cam1": f"{RL}R1"}
    fakes.start(f"{RL}R0")
    fakes.start(f"{RL}R1", loss=300)
    procs = Procs(tmp_path)
    col = _scan(procs, tmp_path, serials, [0.15, 0.3], "-p", "retries=0", "-p", "max_resumes=2")
    try:
        faults = lambda: col.get("camera/events", "scan_event", event="fault")  # noqa: E731
        assert wait_for(lambda: len(faults()) >= 3, 120, 0.2), procs.log("camera")[-3000:]
        time.sleep(3.0)  # no fourth attempt comes
        assert len(faults()) == 3 and {f.fields["station"] for f in faults()} == {0}
        assert all(
            f"serial {RL}R1" in f.fields["detail"]
            and ("incomplete" in f.fields["detail"] or "no frame" in f.fields["detail"])
            for f in faults()
        )
        assert len(col.get("motion/events", "scan_event", event="resumed")) == 2
        assert call(procs.run_dir, "motion/status", {}, 10)["fault"]
        assert col.get("camera/frames") == [] and len(col.get("motion/station_halted")) == 3
    finally:
        col.close()
        procs.close()


@needs_fakes
def test_camera_unplugged_mid_scan_holds_the_beam_then_the_scan_resumes(fakes, tmp_path):
    from nodes.runtime import call
    from tests.motion.mo_helpers import Procs, wait_for

    serials = {"cam0": f"{RL}M0", "cam1": f"{RL}M1"}
    for s in serials.values():
        fakes.start(s)
    procs = Procs(tmp_path)
    stations = [0.15, 0.3, 0.45, 0.6]
    col = _scan(procs, tmp_path, serials, stations)
    try:
        assert wait_for(
            lambda: {m.fields["station"] for m in col.get("camera/frames")} >= {1}, 90, 0.1
        ), procs.log("camera")[-3000:]
        fakes.kill(f"{RL}M1")  # unplugged
        assert wait_for(lambda: col.get("camera/events", "scan_event", event="fault"), 60, 0.1), (
            procs.log("camera")[-3000:]
        )
        fault = col.get("camera/events", "scan_event", event="fault")[0]
        assert f"serial {RL}M1" in fault.fields["detail"]
        held = fault.fields["station"]
        assert wait_for(lambda: col.get("motion/events", "scan_event", event="fault"), 20, 0.1)
        # the beam holds at the station: nothing moves while the camera is away
        p0 = call(procs.run_dir, "motion/status", {}, 10)
        time.sleep(2.0)
        p1 = call(procs.run_dir, "motion/status", {}, 10)
        assert p1["fault"] and p1["station"] == held
        assert max(abs(a - b) for a, b in zip(p0["positions"], p1["positions"], strict=True)) < 1e-4
        assert abs(p1["positions"][0] - stations[held]) < 1e-3
        fakes.start(f"{RL}M1", addr=fakes.addr[f"{RL}M1"])  # plugged in again
        assert wait_for(lambda: col.get("motion/events", "scan_event", event="done"), 90, 0.2), (
            procs.log("camera")[-3000:] + procs.log("motion")[-2000:]
        )
        # "done" and the last station's frames and halt travel on other topics, each with its
        # own socket and the collector's own thread: "done" may come first (the orientation
        # node waits for frames after it too)
        want = sorted(f"{s}/{c}" for s in range(len(stations)) for c in serials)
        ids = lambda: sorted(m.fields["frame_id"] for m in col.get("camera/frames"))  # noqa: E731
        halts = lambda: [m.fields["station"] for m in col.get("motion/station_halted")]  # noqa: E731
        wait_for(lambda: ids() == want and len(halts()) == len(stations) + 1, 10, 0.1)
        assert ids() == want, ids()
        assert col.get("motion/events", "scan_event", event="resumed")[0].fields["station"] == held
        assert halts().count(held) == 2 and len(halts()) == len(stations) + 1, halts()
    finally:
        col.close()
        procs.close()


def node_ready(run_dir, name):
    from nodes.runtime import registry

    return any(
        n.get("node") == name and n["alive"] and n.get("state") in ("ready", "running")
        for n in registry.nodes(run_dir)
    )


def _try(f):
    try:
        return f() or True
    except Exception:
        return False


@needs_fakes
def test_acquire_genicam_launch_triggers_every_camera_inside_each_halted_window(tmp_path):
    """launch/acquire_genicam.toml: drives, motion and one fake camera per rig camera losing
    2 % of its packets; every frame once, whole (the ramp of its own frame id), of the right
    size, format and serial, exposed while the beam stood still."""
    from messages import decode
    from nodes.lib.scan_plan import load_plan
    from nodes.runtime.record import read_messages
    from tests.motion.mo_helpers import env, free_port

    ROOT = fg.__file__.rsplit("/sim/", 1)[0]
    net = fg.free_net(5, first=78)
    prefix = f"T{os.getpid() % 100000}"
    out = tmp_path / "out"
    launch = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "nodes.runtime.cli",
            "launch",
            f"{ROOT}/launch/acquire_genicam.toml",
            "--run-dir",
            str(tmp_path / "run"),
            f"out={out}",
            f"can_port={free_port()}",
            f"cam_net={net}",
            f"serial_prefix={prefix}",
            "pixel_format=Mono8",
            "loss=20",
            "packet_size=8000",
            "--set",
            "motion.heartbeat_timeout=1.5",
        ],  # a loaded CI machine
        cwd=ROOT,
        env=env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        text, _ = launch.communicate(timeout=240)
    except subprocess.TimeoutExpired:
        launch.send_signal(2)  # the launcher stops every process it started
        raise AssertionError(
            "acquire_genicam.toml did not end within 240 s:\n"
            + launch.communicate(timeout=60)[0][-5000:]
        ) from None
    assert launch.returncode == 0, text[-5000:]
    assert "incomplete frame" in text  # packets were lost, frames retried
    plan = load_plan(out / "setup" / "plan.json")
    wall_minus_mono = time.time_ns() - time.monotonic_ns()
    by_topic: dict[str, list] = {}
    for topic, _, fr, _ in read_messages(out / "acquire.mcap"):
        by_topic.setdefault(topic, []).append(decode(fr))
    frames = by_topic["camera/frames"]
    ids = [m.fields["frame_id"] for m in frames]
    assert len(ids) == len(set(ids)) == plan.n_stations * 2
    halted = {m.fields["station"]: m.header.mono_ns for m in by_topic["motion/station_halted"]}
    states = sorted(by_topic["motion/axis_state"], key=lambda m: m.header.mono_ns)
    assert sorted(halted) == list(range(plan.n_stations)) and len(states) > 20
    for m in frames:
        f, st = m.fields, m.fields["station"]
        assert f["serial"] == f"{prefix}-{f['camera']}" and f["pixel_format"] == "Mono8"
        assert f["bayer_pattern"] == "" and f["stamp_ns"] == f["trigger_ns"]
        assert m.arrays["gray"].shape == (240, 320)
        np.testing.assert_array_equal(
            m.arrays["bayer"], fg.ramp_mono8(640, 480, f["device_frame_id"])
        )
        x = plan.stations[st]
        assert f["x_axis"] == pytest.approx(x, abs=2e-5)
        # the halted window: from motion's station_halted until the beam leaves the station
        t0 = halted[st]
        moved = [
            s.header.mono_ns
            for s in states
            if s.header.mono_ns > t0
            and any(
                abs(a["position"] - x) > 5e-4 or not a["target_reached"] for a in s.fields["axes"]
            )
        ]
        t1 = moved[0] if moved else float("inf")  # after the last station it stays
        for t in (f["trigger_ns"], f["device_stamp_ns"]):
            assert t0 <= t - wall_minus_mono <= t1, (st, f["camera"], t0, t - wall_minus_mono, t1)
