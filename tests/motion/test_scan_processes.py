"""The motion node against simulated drive processes over the real hub: a full scan with
flow control (the test plays the camera), every fault scenario once (``tests/motion/
scenarios.py``; the soak harness runs them fifty times under load), limits, e-stop, and an
unattended fault that ends the node."""

import time

import pytest

from tests.motion import scenarios as sc
from tests.motion.mo_helpers import OUR_EDS, VENDOR_EDS, wait_for

STATIONS = [0.15, 0.3, 0.45]


@pytest.fixture
def rig(tmp_path, request):
    eds, extra, stations = getattr(request, "param", (OUR_EDS, (), sc.STATIONS))
    r = sc.Rig(tmp_path, eds=eds, extra=extra, stations=stations)
    try:
        r.start()
        yield r
    finally:
        r.close()


def log_of(rig):
    return rig.procs.log("motion")[-4000:]


@pytest.mark.parametrize(
    "rig",
    [(OUR_EDS, (), STATIONS), (VENDOR_EDS, (), STATIONS)],
    ids=["ours", "vendor"],
    indirect=True,
)
def test_full_scan_halts_at_every_station_once(rig):
    rig.begin()
    assert wait_for(lambda: rig.col.get("motion/events", "scan_event", event="done"), 60), log_of(
        rig
    )
    rig.check_halts()
    assert rig.halted() == list(range(len(STATIONS)))
    st = rig.call("status")
    assert st["max_skew"] < 0.0005 and not st["fault"]  # set-points applied at one SYNC
    # both axes in every state message: a latest topic's subscriber sees the whole beam
    states = rig.col.get("motion/axis_state")
    assert states and all([a["axis"] for a in m.fields["axes"]] == ["a", "b"] for m in states)


@pytest.mark.parametrize("name", [n for n in sc.SCENARIOS if n != "fault during homing"])
def test_fault_scenario_detected_stopped_and_resumed(rig, name):
    rig.begin()
    out = sc.run_scenario(rig, name)
    assert not out.error, out.error + "\n" + log_of(rig)
    assert out.detected and out.resumed
    # the margin a loaded machine needs: detection is measured in the soak harness
    assert out.detection_s < sc.HEARTBEAT_TIMEOUT + 1.5


def test_fault_during_homing_detected_and_homing_completes(rig):
    out = sc.run_scenario(rig, "fault during homing")
    assert not out.error, out.error + "\n" + log_of(rig)
    assert out.detected and out.resumed


def test_moves_outside_the_software_limits_are_refused_before_the_bus(rig):
    with pytest.raises(Exception, match="outside the software limits"):
        rig.call("scan", {"stations": [0.2, 1.5]})  # travel is [0, 1] m
    assert rig.call("status")["job"] == ""  # nothing started, not even homing
    rig.call("home")
    assert wait_for(lambda: rig.call("status")["homed"], 30), log_of(rig)
    with pytest.raises(Exception, match="outside the software limits"):
        rig.call("move_to", {"x": -0.01})
    time.sleep(0.3)
    assert rig.call("status")["positions"] == pytest.approx([0.0, 0.0], abs=1e-5)


def test_estop_topic_and_service_stop_both_axes_from_any_state(rig):
    from nodes.runtime import Publisher

    rig.begin()
    assert sc._next_move(rig) >= 0
    pub = Publisher(rig.procs.run_dir, "motion/estop", "lossless", node="test-estop")
    try:
        t0 = time.monotonic()
        pub.send("estop", {"reason": "operator pressed the button"})
        ts, msg = rig.wait_fault(t0)
        assert msg is not None and msg.fields["source"] == "estop", log_of(rig)
        assert "operator pressed the button" in msg.fields["error_text"]
        assert rig.standing()
        with pytest.raises(Exception, match="faulted"):
            rig.call("move_to", {"x": 0.5})
        rig.reset()
        assert rig.wait_halted(len(rig.halted()), 60)
        t1 = time.monotonic()
        rig.call("estop", {})  # while halted or moving
        ts, msg = rig.wait_fault(t1)
        assert msg is not None and msg.fields["source"] == "estop"
        assert rig.standing()
    finally:
        pub.close(0)


@pytest.mark.parametrize(
    "rig", [(OUR_EDS, ("-p", "fault_timeout=1.5"), sc.STATIONS)], indirect=True
)
def test_fault_not_reset_in_time_ends_the_node_naming_it(rig):
    rig.begin()
    assert rig.wait_halted(0, 30), log_of(rig)
    rig.kill("drive_b")  # nobody resets: an unattended run
    assert wait_for(lambda: rig.col.get("motion/events", "motion_fault"), 5), log_of(rig)
    assert rig.procs.procs["motion"].wait(15) == 1
    log = rig.procs.log("motion")
    assert "fault not reset within 1.5 s, giving up: b: 0x8130 heartbeat lost" in log, log


@pytest.mark.parametrize(
    "rig", [(OUR_EDS, ("-p", "master_heartbeat_timeout=1.5"), sc.STATIONS)], indirect=True
)
def test_a_master_that_gets_the_cpu_late_does_not_call_a_drive_lost(rig):
    """The motion node stopped (SIGSTOP) longer than heartbeat_timeout, three times while
    the beam moves: the heartbeats wait in its socket, and no drive is called lost."""
    import os
    import signal

    rig.begin()
    pid = rig.procs.procs["motion"].pid
    t0 = time.monotonic()
    for _ in range(3):
        sc._next_move(rig)
        os.kill(pid, signal.SIGSTOP)
        time.sleep(sc.HEARTBEAT_TIMEOUT + 0.3)
        os.kill(pid, signal.SIGCONT)
    time.sleep(1.0)
    faults = [m.fields for _, m in rig.faults_since(t0)]
    assert not [f for f in faults if f["source"] == "heartbeat"], faults
    if faults:
        # the master came back later than master_heartbeat_timeout (a very busy machine): the
        # drives stopped themselves, as they must; only that may be reported
        assert all(
            f["error_code"] == 0x8130 and f["source"] in ("emcy", "drive_fault") for f in faults
        ), faults
        return
    k = len(rig.halted())
    assert rig.wait_halted(k + 1, 60), log_of(rig)
    rig.check_halts()


@pytest.mark.parametrize("sig", ["SIGINT", "SIGKILL"])
def test_a_master_stopped_cleanly_releases_its_drives_a_killed_one_does_not(rig, sig):
    """The motion node stopped (SIGINT) switches its drives off and tells them to stop
    watching its heartbeat before it falls silent: no drive faults afterwards. Killed
    (SIGKILL), it cannot: each drive faults itself once the master's heartbeat is gone."""
    import signal

    rig.begin()
    assert wait_for(lambda: rig.halted(), 30), log_of(rig)
    motion = rig.procs.procs["motion"]
    motion.send_signal(getattr(signal, sig))
    motion.wait(10)
    time.sleep(0.5 + 1.0)  # past the drives' master_heartbeat_timeout (the node's default)
    faulted = [
        d for d in ("drive_a", "drive_b") if "no heartbeat from the master" in rig.procs.log(d)
    ]
    if sig == "SIGINT":
        assert faulted == [] and "not released" not in log_of(rig), log_of(rig)
    else:
        assert faulted == ["drive_a", "drive_b"], [rig.procs.log(d)[-2000:] for d in faulted]
