"""The motion node against simulated drive processes over the real hub: a full scan with
flow control (this test plays the camera), faults, kill and restart of a drive."""
import time

import pytest

from tests.motion.mo_helpers import FAST, OUR_EDS, VENDOR_EDS, Collector, Procs, wait_for

STATIONS = [0.15, 0.3, 0.45]
TOPICS = {"motion/station_halted": "lossless", "motion/events": "lossless",
          "motion/axis_state": "latest"}


class Camera:
    """Answers every station_halted with station_captured, like the camera node."""

    def __init__(self, run_dir):
        from nodes.runtime import Publisher
        self.pub = Publisher(run_dir, "camera/events", "lossless", node="test-camera")
        self.answered = set()

    def answer(self, col):
        for m in col.get("motion/station_halted"):
            s = m.fields["station"]
            if s not in self.answered:
                self.answered.add(s)
                self.pub.send("scan_event", {"event": "station_captured", "station": s,
                                             "n_stations": m.fields["n_stations"], "detail": ""})

    def close(self):
        self.pub.close(0)


def start_system(procs, eds=OUR_EDS, extra=()):
    procs.hub()
    procs.drive("drive_a", 1, eds, 0.2)
    procs.drive("drive_b", 2, eds, 0.201)
    col = Collector(procs.run_dir, TOPICS)
    cam = Camera(procs.run_dir)
    procs.node("motion", "nodes.motion", "-p", f"channel={procs.channel}", "-p", f"eds={eds}", *FAST,
               *extra,
               "--input", "camera_events=camera/events",
               "--output", "station_halted=motion/station_halted", "--output", "events=motion/events",
               "--output", "axis_state=motion/axis_state",
               *[a for t, pol in {**TOPICS, "camera/events": "lossless"}.items()
                 for a in ("--policy", f"{t}={pol}")])
    return col, cam


def call(procs, name, body=None, timeout=20):
    from nodes.runtime import call as rt_call
    return rt_call(procs.run_dir, f"motion/{name}", body or {}, timeout)


def run_until_done(procs, col, cam, timeout=60):
    def done():
        cam.answer(col)
        return col.get("motion/events", "scan_event", event="done")
    return wait_for(done, timeout, 0.05)


@pytest.fixture
def procs(tmp_path):
    p = Procs(tmp_path)
    yield p
    p.close()


def wait_ready(procs):
    assert wait_for(lambda: _status(procs), 30), procs.log("motion")


def _status(procs):
    try:
        return call(procs, "status", timeout=2)
    except Exception:
        return None


@pytest.mark.parametrize("eds", [OUR_EDS, VENDOR_EDS], ids=["ours", "vendor"])
def test_full_scan_halts_at_every_station_once(procs, eds):
    col, cam = start_system(procs, eds)
    try:
        wait_ready(procs)
        assert call(procs, "scan", {"stations": STATIONS})["n_stations"] == len(STATIONS)
        assert run_until_done(procs, col, cam), procs.log("motion")
        halted = col.get("motion/station_halted")
        assert [m.fields["station"] for m in halted] == list(range(len(STATIONS)))
        for m in halted:
            # both axes measured at the planned position (10 um counts)
            assert m.fields["x_measured"] == pytest.approx([m.fields["x_plan"]] * 2, abs=2e-5)
        st = call(procs, "status")
        assert st["max_skew"] < 0.002 and not st["fault"]
        states = col.get("motion/axis_state")
        assert {m.fields["axis"] for m in states} == {"a", "b"}
    finally:
        col.close()
        cam.close()


def test_injected_over_current_stops_both_axes_and_reset_resumes(procs):
    import canopen
    from nodes.motion.canbus import open_bus
    col, cam = start_system(procs)
    net = None
    try:
        wait_ready(procs)
        call(procs, "scan", {"stations": STATIONS})
        assert wait_for(lambda: (cam.answer(col), col.get("motion/station_halted", station=1))[1], 30)
        # inject over SDO while the beam moves on to station 2
        net = canopen.Network(open_bus("remote", procs.channel))
        drv = canopen.RemoteNode(2, OUR_EDS)
        net.add_node(drv)
        net.connect()
        drv.sdo.download(0x2F00, 0, bytes([1]))
        t0 = time.monotonic()
        f = wait_for(lambda: col.get("motion/events", "motion_fault"), 5)
        assert f and time.monotonic() - t0 < 1.0
        assert f[0].fields["error_code"] == 0x2310 and f[0].fields["axis"] == "b"
        assert "over-current" in f[0].fields["error_text"]
        time.sleep(0.5)
        st = call(procs, "status")
        p1 = st["positions"]
        time.sleep(0.3)
        assert call(procs, "status")["positions"] == p1            # both axes stand
        with pytest.raises(Exception):
            call(procs, "move_to", {"x": 0.5})                      # refuses until reset
        call(procs, "fault_reset")
        assert run_until_done(procs, col, cam), procs.log("motion")
        halted = [m.fields["station"] for m in col.get("motion/station_halted")]
        assert halted == list(range(len(STATIONS)))                 # none skipped or repeated
        assert col.get("motion/events", "scan_event", event="resumed")
    finally:
        if net is not None:
            net.disconnect()
        col.close()
        cam.close()


def test_killed_drive_is_detected_and_restart_resumes(procs):
    col, cam = start_system(procs)
    try:
        wait_ready(procs)
        call(procs, "scan", {"stations": STATIONS})
        assert wait_for(lambda: (cam.answer(col), col.get("motion/station_halted", station=1))[1], 30)
        cam.answer(col)
        time.sleep(0.15)                       # on its way to station 2
        procs.kill("drive_b")
        t_kill = time.monotonic()
        f = wait_for(lambda: col.get("motion/events", "motion_fault"), 5)
        assert f, procs.log("motion")
        t_fault = next(t for t, m in col.stamped("motion/events") if m.type == "motion_fault")
        assert t_fault - t_kill < 1.0
        assert f[0].fields["axis"] == "b" and f[0].fields["error_code"] == 0x8130
        # the other axis stops
        time.sleep(0.6)
        a = [m for m in col.get("motion/axis_state") if m.fields["axis"] == "a"]
        assert a and a[-1].fields["velocity"] == 0.0
        assert not col.get("motion/station_halted", station=2)       # never reached
        with pytest.raises(Exception):
            call(procs, "fault_reset")                                # drive b still gone
        procs.drive("drive_b", 2, OUR_EDS)      # restarts where its axis stands (state file)
        time.sleep(1.0)
        call(procs, "fault_reset")
        assert run_until_done(procs, col, cam, 90), procs.log("motion")
        halted = [m.fields["station"] for m in col.get("motion/station_halted")]
        assert halted == list(range(len(STATIONS)))
        for m in col.get("motion/station_halted"):
            assert m.fields["x_measured"] == pytest.approx([m.fields["x_plan"]] * 2, abs=2e-5)
    finally:
        col.close()
        cam.close()


def test_fault_not_reset_in_time_ends_the_node_naming_it(procs):
    col, cam = start_system(procs, extra=("-p", "fault_timeout=1.5"))
    try:
        wait_ready(procs)
        call(procs, "scan", {"stations": STATIONS})
        assert wait_for(lambda: (cam.answer(col), col.get("motion/station_halted", station=0))[1], 30)
        procs.kill("drive_b")                  # nobody resets: an unattended run
        assert wait_for(lambda: col.get("motion/events", "motion_fault"), 5), procs.log("motion")
        motion = procs.procs["motion"]
        assert motion.wait(15) == 1
        log = procs.log("motion")
        assert "fault not reset within 1.5 s, giving up: b: 0x8130 heartbeat lost" in log, log
    finally:
        col.close()
        cam.close()


def test_following_error_and_silent_drive_via_the_inject_service(procs):
    from nodes.runtime import call as rt_call
    # a following-error window below the skew bound, so that the drive trips first
    col, cam = start_system(procs, extra=("-p", "following_error_window=0.001"))
    try:
        wait_ready(procs)
        call(procs, "scan", {"stations": STATIONS})
        assert wait_for(lambda: (cam.answer(col), col.get("motion/station_halted", station=0))[1], 30)
        rt_call(procs.run_dir, "drive_a/inject", {"fault": "following_error"})
        cam.answer(col)
        f = wait_for(lambda: col.get("motion/events", "motion_fault"), 5)
        assert f and f[0].fields["axis"] == "a" and f[0].fields["error_code"] == 0x8611
        call(procs, "fault_reset")
        assert wait_for(lambda: (cam.answer(col), col.get("motion/station_halted", station=1))[1], 30)
        rt_call(procs.run_dir, "drive_b/inject", {"fault": "silent"})
        t0 = time.monotonic()
        f = wait_for(lambda: col.get("motion/events", "motion_fault", axis="b"), 5)
        assert f and f[0].fields["error_code"] == 0x8130 and time.monotonic() - t0 < 1.0
        rt_call(procs.run_dir, "drive_b/inject", {"fault": "answer"})
        time.sleep(0.5)
        assert call(procs, "fault_reset")["homed"] is False      # squared again by homing
        halted = [m.fields["station"] for m in col.get("motion/station_halted")]
        assert halted == [0, 1]                                   # nothing halted twice
    finally:
        col.close()
        cam.close()
