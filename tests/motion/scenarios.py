"""Fault scenarios on a running beam: the motion node against two simulated drive processes
over the real CAN hub, with a camera stand-in that answers every halted station.

One ``Rig`` runs a long scan; each scenario injects one fault in its phase, measures the
time from the injection to the ``motion_fault`` message, checks that both axes stand, resets
and checks that the scan resumed at the right station. The tests run each scenario once or
twice, the soak harness (``tests/soak/soak_motion.py``) fifty times under a CPU burner.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

from tests.motion.mo_helpers import FAST, OUR_EDS, Collector, Procs, wait_for

TOPICS = {
    "motion/station_halted": "lossless",
    "motion/events": "lossless",
    "motion/axis_state": "latest",
}
HEARTBEAT_TIMEOUT = 0.35
# back and forth over the bin: every station is a move of 0.15 m or more
STATIONS = [0.15, 0.45, 0.3, 0.6] * 100


class ScenarioFailed(AssertionError):
    pass


@dataclass
class Outcome:
    scenario: str
    detected: bool = False
    detection_s: float | None = None
    resumed: bool = False
    error: str = ""
    notes: list[str] = field(default_factory=list)
    sim_late: int = 0  # heartbeats the simulated drives sent late during the run
    master_late: int = 0  # SYNC slots lost and heartbeats sent late by the master
    sim_max_late_ms: float = 0.0  # the latest heartbeat of a simulated drive in the run
    master_max_late_ms: float = 0.0  # the master's latest heartbeat in the run


class Camera(threading.Thread):
    """Answers every station_halted with station_captured, like the camera node; ``hold``
    keeps it from answering (the beam then stands halted at the station)."""

    def __init__(self, run_dir, col):
        from nodes.runtime import Publisher

        super().__init__(daemon=True)
        self.pub = Publisher(run_dir, "camera/events", "lossless", node="test-camera")
        self.col = col
        self.answered: set[int] = set()
        self.hold = threading.Event()
        self._quit = threading.Event()
        self._lock = threading.Lock()

    def run(self):
        while not self._quit.wait(0.02):
            if self.hold.is_set():
                continue
            with self._lock:
                for m in self.col.get("motion/station_halted"):
                    s = m.fields["station"]
                    if s not in self.answered:
                        self.answered.add(s)
                        self.pub.send(
                            "scan_event",
                            {
                                "event": "station_captured",
                                "station": s,
                                "n_stations": m.fields["n_stations"],
                                "detail": "",
                            },
                        )

    def close(self):
        self._quit.set()
        self.join(2)
        self.pub.close(0)


class Rig:
    """hub, drive_a, drive_b, motion, camera stand-in and collectors, in ``tmp``."""

    def __init__(self, tmp, eds: str = OUR_EDS, extra=(), stations=STATIONS):
        self.procs = Procs(tmp)
        self.eds = eds
        self.extra = tuple(extra)
        self.stations = list(stations)
        self._col: Collector | None = None
        self._cam: Camera | None = None

    @property
    def col(self) -> Collector:
        if self._col is None:
            raise RuntimeError("the rig is not started")
        return self._col

    @property
    def cam(self) -> Camera:
        if self._cam is None:
            raise RuntimeError("the rig is not started")
        return self._cam

    # --- processes -----------------------------------------------------------------------
    def start(self) -> Rig:
        p = self.procs
        p.hub()
        p.drive("drive_a", 1, self.eds, 0.2)
        p.drive("drive_b", 2, self.eds, 0.201)
        self._col = Collector(p.run_dir, TOPICS)
        self._cam = Camera(p.run_dir, self._col)
        self._cam.start()
        p.node(
            "motion",
            "nodes.motion",
            "-p",
            f"channel={p.channel}",
            "-p",
            f"eds={self.eds}",
            *FAST,
            "-p",
            f"heartbeat_timeout={HEARTBEAT_TIMEOUT}",
            "-p",
            "travel=[0.0, 1.0]",
            # a following-error window below the skew bound: a stalled drive trips first
            "-p",
            "following_error_window=0.001",
            *self.extra,
            "--input",
            "camera_events=camera/events",
            "--input",
            "estop=motion/estop",
            "--output",
            "station_halted=motion/station_halted",
            "--output",
            "events=motion/events",
            "--output",
            "axis_state=motion/axis_state",
            *[
                a
                for t, pol in {
                    **TOPICS,
                    "camera/events": "lossless",
                    "motion/estop": "lossless",
                }.items()
                for a in ("--policy", f"{t}={pol}")
            ],
        )
        if not wait_for(lambda: self._status(), 60):
            raise ScenarioFailed("motion node not ready:\n" + self.procs.log("motion"))
        return self

    def close(self) -> None:
        if self._cam:
            self._cam.close()
        if self._col:
            self._col.close()
        self.procs.close()

    def call(self, name: str, body=None, timeout: float = 20):
        from nodes.runtime import call

        return call(self.procs.run_dir, f"motion/{name}", body or {}, timeout)

    def _status(self):
        try:
            return self.call("status", timeout=2)
        except Exception:
            return None

    def drive_call(self, drive: str, name: str, body=None, timeout: float = 10):
        from nodes.runtime import call

        return call(self.procs.run_dir, f"{drive}/{name}", body or {}, timeout)

    def inject(self, drive: str, fault: str) -> float:
        """Injects ``fault``; returns the monotonic time just before the request."""
        t = time.monotonic()
        self.drive_call(drive, "inject", {"fault": fault})
        return t

    def kill(self, drive: str) -> float:
        t = time.monotonic()
        self.procs.kill(drive)
        return t

    def restart(self, drive: str) -> None:
        """Start the drive's process again (where its axis stands) and wait until it serves."""
        node_id = {"drive_a": 1, "drive_b": 2}[drive]
        self.procs.drive(drive, node_id, self.eds)
        if not wait_for(lambda: self._drive_up(drive), 60):
            raise ScenarioFailed(f"{drive} did not come back:\n" + self.procs.log(drive))

    def _drive_up(self, drive):
        try:
            return self.drive_call(drive, "status", timeout=2)
        except Exception:
            return None

    # --- readings ------------------------------------------------------------------------
    def faults_since(self, t: float, axis: str | None = None):
        return [
            (ts, m)
            for ts, m in self.col.stamped("motion/events")
            if ts >= t and m.type == "motion_fault" and (axis is None or m.fields["axis"] == axis)
        ]

    def wait_fault(self, t: float, axis: str | None = None, timeout: float = 10.0):
        """The first motion_fault (for ``axis``) that arrived after ``t``: (arrival, msg)."""
        got = wait_for(lambda: self.faults_since(t, axis), timeout, 0.005)
        return got[0] if got else (None, None)

    def halted(self) -> list[int]:
        return [m.fields["station"] for m in self.col.get("motion/station_halted")]

    def wait_halted(self, station: int, timeout: float = 60) -> bool:
        return bool(wait_for(lambda: station in self.halted(), timeout, 0.01))

    def moving(self) -> bool:
        """An axis moved between its last two states (not every drive maps its velocity)."""
        states = self.col.get("motion/axis_state")[-2:]
        if len(states) < 2:
            return False
        before, now = ({a["axis"]: a["position"] for a in m.fields["axes"]} for m in states)
        return any(abs(now[k] - before[k]) > 0.002 for k in now.keys() & before.keys())

    def wait_moving(self, timeout: float = 30) -> bool:
        return bool(wait_for(self.moving, timeout, 0.005))

    def standing(self, settle: float = 0.4) -> bool:
        """Both axes stand still (positions unchanged over ``settle`` s after braking)."""

        def still():
            a = self.call("status")["positions"]
            time.sleep(0.15)
            return a == self.call("status")["positions"]

        return bool(wait_for(still, 3.0 + settle, 0.05))

    def reset(self, attempts_s: float = 20.0) -> dict:
        """fault_reset, once the drives answer (a drive that was silent or restarted needs a
        heartbeat period or two after it answers before the reset can see it)."""
        end = time.monotonic() + attempts_s
        while True:
            try:
                return self.call("fault_reset")
            except Exception as e:
                if "not answering" not in str(e) or time.monotonic() > end:
                    raise
                time.sleep(0.1)

    def check_halts(self) -> None:
        """Every station halted at once, in order, both axes at the plan."""
        halted = self.col.get("motion/station_halted")
        idx = [m.fields["station"] for m in halted]
        if idx != list(range(len(idx))):
            raise ScenarioFailed(f"stations halted out of order or twice: {idx}")
        for m in halted:
            x = m.fields["x_plan"]
            if any(abs(v - x) > 2e-5 for v in m.fields["x_measured"]):
                raise ScenarioFailed(
                    f"station {m.fields['station']}: axes at {m.fields['x_measured']}, plan {x}"
                )

    def lateness(self) -> tuple[int, int]:
        """(late heartbeats of the simulated drives, late SYNCs + heartbeats of the master)."""
        sim = 0
        for d in ("drive_a", "drive_b"):
            st = self._drive_up(d) if d in self.procs.procs else None
            sim += st["heartbeats_late"] if st else 0
        st = self._status() or {}
        return sim, st.get("sync_late", 0) + st.get("heartbeats_late", 0)

    def max_heartbeat_late_ms(self, name: str, t0: float, t1: float) -> float:
        """The largest lateness a process logged for its heartbeats between wall times t0, t1."""
        import datetime
        import re

        worst = 0.0
        for line in self.procs.log(name).splitlines():
            m = re.match(r"(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) .*heartbeat (\d+) ms late", line)
            if m:
                t = datetime.datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp()
                if t0 <= t <= t1:
                    worst = max(worst, float(m.group(2)))
        return worst

    def begin(self) -> None:
        self.call("scan", {"stations": self.stations})


# --- scenarios ----------------------------------------------------------------------------
def _next_move(rig: Rig) -> int:
    """Wait for the beam to be on its way to a station; returns that station."""
    k = len(rig.halted())
    if not rig.wait_halted(k - 1 if k else 0, 60):
        raise ScenarioFailed("the scan does not advance:\n" + rig.procs.log("motion")[-3000:])
    if not rig.wait_moving(30):
        raise ScenarioFailed("the beam does not move on")
    return len(rig.halted())


def _detect(
    rig: Rig,
    out: Outcome,
    t0: float,
    axis: str | None,
    code: int | None = None,
    timeout: float = 10.0,
):
    ts, msg = rig.wait_fault(t0, axis, timeout)
    if msg is None:
        raise ScenarioFailed(f"no motion_fault{' for ' + axis if axis else ''} within {timeout} s")
    # the statusword may show the fault before the EMCY names it: the code must come too
    if code is not None and not wait_for(
        lambda: [m for _, m in rig.faults_since(t0, axis) if m.fields["error_code"] == code], 3.0
    ):
        got = [
            (hex(m.fields["error_code"]), m.fields["source"]) for _, m in rig.faults_since(t0, axis)
        ]
        raise ScenarioFailed(f"faults {got}, expected one with 0x{code:04X}")
    out.detected = True
    out.detection_s = ts - t0
    if not rig.standing():
        raise ScenarioFailed("the axes do not stand after the fault")
    return msg


def _resume(rig: Rig, out: Outcome, station: int) -> None:
    """After the reset the scan goes on: ``station`` is the next one halted at."""
    if not rig.wait_halted(station, 60):
        raise ScenarioFailed(
            f"no halt at station {station} after the reset; halted {rig.halted()[-5:]}"
        )
    rig.check_halts()
    out.resumed = True


def _drive_fault_while_moving(rig: Rig, out: Outcome, drive: str, fault: str, code: int) -> None:
    station = _next_move(rig)
    t0 = rig.inject(drive, fault)
    _detect(rig, out, t0, drive[-1], code)
    rig.reset()
    _resume(rig, out, station)


def over_current(rig: Rig, out: Outcome) -> None:
    _drive_fault_while_moving(rig, out, "drive_b", "over_current", 0x2310)


def following_error(rig: Rig, out: Outcome) -> None:
    _drive_fault_while_moving(rig, out, "drive_a", "following_error", 0x8611)


def silent_drive(rig: Rig, out: Outcome) -> None:
    station = _next_move(rig)
    t0 = rig.inject("drive_b", "silent")
    _detect(rig, out, t0, "b", 0x8130)
    rig.inject("drive_b", "answer")
    rig.reset()
    _resume(rig, out, station)


def silent_then_answering(rig: Rig, out: Outcome) -> None:
    """The drive answers again before anyone resets: the master must still hold the beam,
    and the reset squares it by homing (the axis may have run on while unheard)."""
    station = _next_move(rig)
    t0 = rig.inject("drive_a", "silent")
    _detect(rig, out, t0, "a", 0x8130)
    rig.inject("drive_a", "answer")
    time.sleep(0.3)
    if not rig.standing():
        raise ScenarioFailed("the beam moved when the silent drive answered again")
    rig.reset()
    _resume(rig, out, station)


def drive_killed(rig: Rig, out: Outcome) -> None:
    station = _next_move(rig)
    t0 = rig.kill("drive_b")
    _detect(rig, out, t0, "b", 0x8130)
    rig.restart("drive_b")
    rig.reset()
    _resume(rig, out, station)


def drive_restarted(rig: Rig, out: Outcome) -> None:
    """Killed and started again at once: the master sees a boot-up (or a heartbeat gap)."""
    station = _next_move(rig)
    t0 = rig.kill("drive_a")
    rig.restart("drive_a")
    msg = _detect(rig, out, t0, "a")
    out.notes.append(msg.fields["source"])
    rig.reset()
    _resume(rig, out, station)


def both_drives(rig: Rig, out: Outcome) -> None:
    station = _next_move(rig)
    t0 = time.monotonic()
    threads = [
        threading.Thread(target=rig.inject, args=(d, "over_current"))
        for d in ("drive_a", "drive_b")
    ]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    _detect(rig, out, t0, None, 0x2310)
    if not wait_for(lambda: {m.fields["axis"] for _, m in rig.faults_since(t0)} >= {"a", "b"}, 5):
        raise ScenarioFailed("only one of the two drive faults was reported")
    rig.reset()
    _resume(rig, out, station)


def during_homing(rig: Rig, out: Outcome) -> None:
    """A fault while the beam homes (homing commanded between scans)."""
    if not wait_for(lambda: rig.call("status")["phase"] == "idle", 60):
        raise ScenarioFailed("the beam does not come to rest")
    if rig.call("status")["homed"]:
        rig.call("move_to", {"x": 0.5})  # away from the switch, so that homing moves
        if not wait_for(
            lambda: (lambda s: s["phase"] == "idle" and abs(s["positions"][0] - 0.5) < 1e-3)(
                rig.call("status")
            ),
            30,
        ):
            raise ScenarioFailed("move_to 0.5 m did not arrive")
    rig.call("home")
    if not rig.wait_moving(10):
        raise ScenarioFailed("homing does not move the axes")
    t0 = rig.inject("drive_a", "over_current")
    _detect(rig, out, t0, "a", 0x2310)
    rig.reset()
    rig.call("home")
    if not wait_for(
        lambda: rig.call("status")["homed"] and rig.call("status")["phase"] == "idle", 60
    ):
        raise ScenarioFailed("homing after the reset did not complete")
    out.resumed = True


def _held_station(rig: Rig) -> int:
    """With the camera holding its answers, the station the beam now stands at."""
    held = wait_for(lambda: [s for s in rig.halted() if s not in rig.cam.answered], 60, 0.01)
    if not held:
        raise ScenarioFailed("no halt at the next station")
    return held[0]


def while_halted(rig: Rig, out: Outcome) -> None:
    """A fault while the beam stands at a station and the cameras capture: after the reset
    the station is not halted at twice and the scan goes on once it is captured."""
    rig.cam.hold.set()
    try:
        k = _held_station(rig)
        t0 = rig.inject("drive_b", "over_current")
        _detect(rig, out, t0, "b", 0x2310)
        rig.reset()
    finally:
        rig.cam.hold.clear()
    _resume(rig, out, k + 1)


def bumped_then_fault(rig: Rig, out: Outcome) -> None:
    """An axis pushed 1.5 mm while the beam stands at a station (under max_skew: no fault),
    then a fault: the reset finds the axes 1.5 mm apart, more than ``resume_skew_share`` of
    max_skew leaves to a move, and homes the beam before the scan goes on."""
    rig.cam.hold.set()
    try:
        k = _held_station(rig)
        rig.inject("drive_b", "bump")
        if not wait_for(lambda: rig.call("status")["max_skew"] > 0.001, 5):
            raise ScenarioFailed(f"the bump did not show as skew: {rig.call('status')}")
        t0 = rig.inject("drive_b", "over_current")
        _detect(rig, out, t0, "b", 0x2310)
        rig.reset()
        if "homing needed" not in rig.procs.log("motion"):
            raise ScenarioFailed("the reset moved on from a 1.5 mm skew without homing")
    finally:
        rig.cam.hold.clear()
    _resume(rig, out, k + 1)


def during_reset(rig: Rig, out: Outcome) -> None:
    """A second fault arrives while the first one is being reset: it is reported, the beam
    stays stopped, and a second reset resumes the scan."""
    station = _next_move(rig)
    t0 = rig.inject("drive_a", "over_current")
    _detect(rig, out, t0, "a", 0x2310)
    result = {}

    def reset():
        try:
            result["reply"] = rig.call("fault_reset")
        except Exception as e:
            result["error"] = str(e)

    th = threading.Thread(target=reset)
    t1 = time.monotonic()
    th.start()
    rig.inject("drive_b", "over_current")
    th.join(30)
    ts, msg = rig.wait_fault(t1, "b")
    if msg is None:
        raise ScenarioFailed("the fault during the reset was not reported")
    out.detection_s = ts - t1
    if "error" in result:
        # it came while the reset ran: the reset gave up and the beam stands
        out.notes.append("reset interrupted")
        if not rig.standing():
            raise ScenarioFailed("the axes do not stand after the second fault")
        rig.reset()
    else:
        # it came before the reset began: reported first, then reset with the other
        out.notes.append("reset with the first")

        def reset_event():
            return "reset" in [
                m.fields["event"]
                for t, m in rig.col.stamped("motion/events")
                if t >= ts and m.type == "scan_event"
            ]

        # the reply comes on its own socket and can overtake the event published before it
        replied = time.monotonic()
        if not reset_event():
            if not wait_for(reset_event, 5.0, 0.002):
                raise ScenarioFailed(
                    "a reset succeeded but no reset event followed the second fault"
                )
            out.notes.append(f"reset event {1000 * (time.monotonic() - replied):.0f} ms after")
    _resume(rig, out, station)


SCENARIOS = {
    "over-current EMCY": over_current,
    "following error": following_error,
    "silent drive": silent_drive,
    "silent, then answering": silent_then_answering,
    "drive process killed": drive_killed,
    "drive restarted": drive_restarted,
    "both drives at once": both_drives,
    "fault during homing": during_homing,
    "fault while halted": while_halted,
    "fault during a reset": during_reset,
    "bumped, then a fault": bumped_then_fault,
}


def run_scenario(rig: Rig, name: str) -> Outcome:
    out = Outcome(name)
    w0 = time.time()
    sim0, master0 = rig.lateness()
    try:
        SCENARIOS[name](rig, out)
    except Exception as e:
        out.error = f"{type(e).__name__}: {e}"
    sim1, master1 = rig.lateness()
    # a drive restarted in the run counts from 0 again
    out.sim_late = sim1 - sim0 if sim1 >= sim0 else sim1
    out.master_late = master1 - master0 if master1 >= master0 else master1
    w1 = time.time()
    out.sim_max_late_ms = max(rig.max_heartbeat_late_ms(d, w0, w1) for d in ("drive_a", "drive_b"))
    out.master_max_late_ms = rig.max_heartbeat_late_ms("motion", w0, w1)
    return out
