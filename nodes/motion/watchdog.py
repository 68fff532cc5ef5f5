"""The beam's fault watchdog: every fault seen and both axes stopped, whatever the event
loop is doing.

Detection runs in the bus thread (an EMCY, a statusword, a boot-up or a position sample is
judged the moment its frame is dispatched) and in a thread of its own (heartbeat deadlines,
which no frame announces). Either way every axis is quick-stopped at once, before the event
loop hears of it; the loop then publishes what ``take()`` hands it. The node's event loop can
be busy (a service, a reset over SDO) or late (a loaded machine): the beam is stopped anyway.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

from nodes.lib import cia402 as c

log = logging.getLogger("motion.watchdog")

MOTION_PHASES = ("homing", "ack", "moving")
SYNC_WINDOW_S = 0.002  # the drives' answers to one SYNC on a 500 kbit/s bus: well within


@dataclass(frozen=True)
class Fault:
    axis: str
    error_code: int
    error_text: str
    # emcy | drive_fault | following_error | heartbeat | bootup | skew | state | timeout |
    # stop | estop | limit | homing | camera | capture_timeout
    source: str


class FaultWatch:
    """Watches the axes of one beam; quick-stops all of them on the first sign of a fault.

    Guarantee: a fault is latched and every axis quick-stopped within ``period_s`` of the
    moment it is visible to the master (a frame dispatched, a heartbeat deadline passed with
    nothing unread on the bus), in every phase, including while faulted and while a reset
    runs. Each fault (axis, source) is handed out once by ``take()`` until ``clear()``.
    """

    def __init__(
        self,
        axes,
        counts_per_metre: float,
        *,
        heartbeat_timeout_s: float,
        max_skew_m: float,
        skew_samples: int = 3,
        period_s: float = 0.01,
        rx_pending=lambda: False,
        on_fault=None,
    ):
        self.axes = list(axes)
        self.cpm = float(counts_per_metre)
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self.max_skew_m = float(max_skew_m)
        self.skew_samples = int(skew_samples)
        self.period_s = float(period_s)
        self.rx_pending = rx_pending
        self.on_fault = on_fault
        self.phase = "idle"  # idle | homing | ack | moving | fault (the beam's)
        self.homed = False
        # axes whose statusword FAULT is expected: a reset walks them out of it
        self.resetting: frozenset[str] = frozenset()
        self.armed = False  # from the end of the boot: before, the drives start up
        self.max_skew_seen_m = 0.0
        self.first: Fault | None = None
        self.count = 0  # faults latched since the start (a reset compares it)
        self._lock = threading.RLock()
        self._seen: set[tuple[str, str]] = set()
        self._new: list[Fault] = []
        self._bootups = {ax.name: 0 for ax in self.axes}
        self._skew_over = 0
        self._skew_t = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fault-watch", daemon=True)
        for ax in self.axes:
            ax.listeners.append(self._on_frame)

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(1.0)

    # --- latching ------------------------------------------------------------------------
    def trip(self, fault: Fault) -> bool:
        """Latch ``fault`` and quick-stop every axis; False if it was already latched."""
        with self._lock:
            key = (fault.axis, fault.source)
            if key in self._seen:
                return False
            self._seen.add(key)
            self._new.append(fault)
            self.count += 1
            first = self.first is None
            if first:
                self.first = fault
            self.phase = "fault"
        for ax in self.axes:
            ax.quick_stop()
        log.error(
            "fault on %s: 0x%04X %s (%s)",
            fault.axis,
            fault.error_code,
            fault.error_text,
            fault.source,
        )
        if self.on_fault is not None:
            self.on_fault()
        return True

    def advance(self, expected: str, new: str, homed: bool | None = None) -> bool:
        """The event loop's phase change, made only if no fault came in between (a trip from
        the bus thread is never overwritten by a step that began before it)."""
        with self._lock:
            if self.phase != expected or self.first is not None:
                return False
            self.phase = new
            if homed is not None:
                self.homed = homed
            return True

    def take(self) -> list[Fault]:
        """Faults latched since the last call, in order."""
        with self._lock:
            new, self._new = self._new, []
        return new

    def take_counted(self) -> tuple[list[Fault], int]:
        """``take()`` and ``count`` read at one moment: a reset that begins from that count
        is interrupted by exactly the faults not handed out here."""
        with self._lock:
            return self.take(), self.count

    def faulted_axes(self) -> frozenset[str]:
        """The axes with a fault latched since the last ``clear`` (``beam`` for the beam's
        own: skew, timeouts, stops)."""
        with self._lock:
            return frozenset(axis for axis, _ in self._seen)

    def latest(self) -> Fault | None:
        """The fault latched last and not yet taken, else the first since the last clear."""
        with self._lock:
            return self._new[-1] if self._new else self.first

    def clear(self, since: int) -> Fault | None:
        """After a reset that began at ``count == since``: forget the latched faults and let
        the axes move again, unless a fault came during the reset (returned, nothing cleared)."""
        with self._lock:
            if self.count > since:
                return self.latest()
            self._seen.clear()
            self._new.clear()
            self.first = None
            self._skew_over = 0
            self._bootups = {ax.name: ax.bootups for ax in self.axes}
            for ax in self.axes:
                ax.clear_trip()
            self.phase = "idle"
        return None

    def arm(self) -> None:
        """The drives are configured: watch from now on (boot-ups so far were theirs)."""
        with self._lock:
            self._bootups = {ax.name: ax.bootups for ax in self.axes}
            self.armed = True
        if not self._thread.is_alive():
            self._thread.start()

    def _on_frame(self, ax, what: str) -> None:
        if not self.armed:
            return
        if what == "emcy":
            self._check_emcy(ax)
        elif what == "heartbeat":
            self._check_bootup(ax)
        elif what == "sample":
            self._check_state(ax)
            self._check_skew()

    def _check_emcy(self, ax) -> None:
        for e in ax.take_emcy():
            if e.code & 0xFF00:
                self.trip(Fault(ax.name, e.code, c.error_text(e.code), "emcy"))

    def _check_bootup(self, ax) -> None:
        with self._lock:
            n, seen = ax.bootups, self._bootups.get(ax.name, 0)
            if n <= seen:
                return
            self._bootups[ax.name] = n
        self.trip(Fault(ax.name, 0x8130, f"node {ax.id} restarted (boot-up received)", "bootup"))

    def _check_heartbeat(self, ax) -> None:
        age = ax.heartbeat_age()
        if age <= self.heartbeat_timeout_s:
            return
        if self.rx_pending():
            return  # frames wait unread in the master: its own lateness, judge after them
        age = ax.heartbeat_age()
        if age > self.heartbeat_timeout_s:
            self.trip(
                Fault(
                    ax.name,
                    0x8130,
                    f"heartbeat lost: node {ax.id} silent for {age:.2f} s",
                    "heartbeat",
                )
            )

    def _check_state(self, ax) -> None:
        sw = ax.sw
        st = c.state_of(sw)
        if st in c.FAULT_STATES and ax.name not in self.resetting:
            code = ax.error_code or 0x1000
            self.trip(Fault(ax.name, code, c.error_text(code), "drive_fault"))
        phase = self.phase
        mode = ax.tpdo_values.get(0x6061, c.MODES["profile_position"])  # SDO-only: the node set it
        if (
            phase in ("ack", "moving")
            and mode == c.MODES["profile_position"]
            and sw & c.SW_FOLLOWING_ERROR
        ):
            self.trip(Fault(ax.name, 0x8611, c.error_text(0x8611), "following_error"))
        if phase in MOTION_PHASES and st != "OPERATION ENABLED":
            self.trip(Fault(ax.name, 0x1000, f"drive left OPERATION ENABLED ({st})", "state"))

    def _check_skew(self) -> None:
        # while faulted the axes stand where their stops left them: the reset judges that skew
        if len(self.axes) < 2 or not self.homed or self.phase == "fault":
            return
        stamps = [ax.sample_t for ax in self.axes]
        # only positions answering the same SYNC are compared, each SYNC once (the producer
        # keeps SYNCs at least half a cycle apart; answers to one SYNC are within the window)
        if max(stamps) - min(stamps) > SYNC_WINDOW_S or max(stamps) <= self._skew_t:
            return
        with self._lock:
            self._skew_t = max(stamps)
            pos = [ax.position / self.cpm for ax in self.axes]
            skew = max(pos) - min(pos)
            self._skew_over = self._skew_over + 1 if skew > self.max_skew_m else 0
            self.max_skew_seen_m = max(self.max_skew_seen_m, skew)
            over = self._skew_over >= self.skew_samples
        if over:
            self.trip(
                Fault(
                    "beam",
                    0x8612,
                    f"axis skew {skew * 1000:.2f} mm exceeds {self.max_skew_m * 1000:.2f} mm",
                    "skew",
                )
            )

    def check_all(self) -> None:
        """Every check on every axis (the watchdog thread's round)."""
        for ax in self.axes:
            self._check_emcy(ax)
            self._check_heartbeat(ax)
            self._check_bootup(ax)

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            if not self.armed:
                continue
            try:
                self.check_all()
            except Exception as e:  # never let the watchdog die silently
                log.exception("fault watch round failed: %s", e)
