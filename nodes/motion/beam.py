"""The beam: two CiA 402 axes that carry one beam, moved in step, watched for faults.

``BeamController.step()`` is called at a fixed rate by the motion node; it never blocks
on the bus (it reads the latest TPDO values and sends RPDOs) and returns what happened.
Set-up and fault reset (``boot``, ``fault_reset``) use SDO and block for a few 100 ms.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass

from nodes.motion import cia402 as c
from nodes.motion.axis import Axis, MotionError

log = logging.getLogger("motion.beam")


@dataclass(frozen=True)
class Fault:
    axis: str
    error_code: int
    error_text: str
    source: str     # emcy | drive_fault | following_error | heartbeat | bootup | skew | timeout | state | stop


@dataclass(frozen=True)
class Arrived:
    target_m: float
    x_measured: list[float]     # per axis, metres


@dataclass(frozen=True)
class Homed:
    x_measured: list[float]


class BeamController:
    """Two (or more) axes moved as one. Positions in metres through ``counts_per_metre``."""

    def __init__(self, axes: list[Axis], counts_per_metre: float, *, max_skew_m: float = 0.002,
                 heartbeat_timeout_s: float = 0.35, move_timeout_s: float = 120.0,
                 arrive_window_m: float = 0.0002):
        if len(axes) < 1:
            raise ValueError("a beam needs at least one axis")
        if not counts_per_metre > 0:
            raise ValueError(f"counts_per_metre must be > 0, got {counts_per_metre}")
        self.axes = axes
        self.cpm = float(counts_per_metre)
        self.max_skew_m = float(max_skew_m)
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self.move_timeout_s = float(move_timeout_s)
        self.arrive_window_m = float(arrive_window_m)
        self.phase = "idle"          # idle | homing | ack | moving | fault
        self.homed = False
        self.fault: Fault | None = None
        self.target_m: float | None = None
        self.max_skew_seen_m = 0.0
        self.skew_samples = 3
        self._skew_over = 0
        self._t0 = 0.0

    # --- set-up --------------------------------------------------------------------------
    def boot(self) -> None:
        for ax in self.axes:
            ax.configure()
        for ax in self.axes:
            ax.enable()
            ax.set_mode("profile_position")
        self.homed = False
        self.phase = "idle"

    def positions_m(self) -> list[float]:
        return [ax.position / self.cpm for ax in self.axes]

    def skew_m(self) -> float:
        p = self.positions_m()
        return max(p) - min(p)

    def _require_ready(self, what: str) -> None:
        if self.fault is not None:
            raise MotionError(f"cannot {what}: beam is faulted ({self.fault.axis}: "
                              f"{self.fault.error_text}); reset first")
        if self.phase != "idle":
            raise MotionError(f"cannot {what}: beam is busy ({self.phase})")

    # --- commands ------------------------------------------------------------------------
    def start_home(self) -> None:
        self._require_ready("home")
        for ax in self.axes:
            ax.set_mode("homing")
        for ax in self.axes:
            ax.command_home()
        self.homed = False
        self.phase = "homing"
        self._t0 = time.monotonic()

    def start_move(self, x_m: float) -> None:
        self._require_ready("move")
        if not self.homed:
            raise MotionError("cannot move: the axes are not homed")
        target = int(round(x_m * self.cpm))
        for ax in self.axes:        # back to back: both start within one bus round trip
            ax.command_move(target)
        self.target_m = float(x_m)
        self.phase = "ack"
        self._t0 = time.monotonic()

    def stop(self, reason: str = "stop requested") -> Fault:
        return self._trip(Fault("beam", 0, reason, "stop"))

    def fault_reset(self) -> None:
        """Reset faults on every axis and re-enable; reconfigures a drive that restarted."""
        for ax in self.axes:
            if ax.heartbeat_age() > self.heartbeat_timeout_s:
                raise MotionError(f"cannot reset: axis {ax.name} (node {ax.id}) is not answering "
                                  f"(no heartbeat for {ax.heartbeat_age():.1f} s)")
        end = time.monotonic() + 2.0
        # let braking finish first: a drive still reacting may trip again after the reset
        while any(c.state_of(ax.sw) in ("QUICK STOP ACTIVE", "FAULT REACTION ACTIVE")
                  for ax in self.axes) and time.monotonic() < end:
            time.sleep(0.02)
        for ax in self.axes:
            if ax.bootups or not ax.configured:
                log.warning("axis %s restarted: configuring it again, homing needed", ax.name)
                ax.configure()
                self.homed = False
        for ax in self.axes:
            ax.take_emcy()
            ax.enable()
            ax.set_mode("profile_position")
        if self.homed and len(self.axes) > 1 and self.skew_m() > self.max_skew_m:
            # the axes stopped apart (one tripped, the other was quick-stopped after it):
            # square the beam again by homing both before moving on
            log.warning("beam stopped with %.2f mm skew: homing needed", self.skew_m() * 1000)
            self.homed = False
        self._skew_over = 0
        self.fault = None
        self.phase = "idle"

    # --- the cyclic step -----------------------------------------------------------------
    def _trip(self, fault: Fault) -> Fault:
        for ax in self.axes:
            ax.quick_stop()
        if self.fault is None:
            self.fault = fault
        self.phase = "fault"
        log.error("fault on %s: 0x%04X %s (%s)", fault.axis, fault.error_code, fault.error_text,
                  fault.source)
        return fault

    def _detect(self) -> Fault | None:
        for ax in self.axes:
            for e in ax.take_emcy():
                if e.code & 0xFF00:
                    return Fault(ax.name, e.code, c.error_text(e.code), "emcy")
            if ax.heartbeat_age() > self.heartbeat_timeout_s:
                return Fault(ax.name, 0x8130, f"heartbeat lost: node {ax.id} silent for "
                             f"{ax.heartbeat_age():.2f} s", "heartbeat")
            if ax.bootups:
                return Fault(ax.name, 0x8130, f"node {ax.id} restarted (boot-up received)",
                             "bootup")
            st = c.state_of(ax.sw)
            if st in ("FAULT", "FAULT REACTION ACTIVE"):
                code = ax.error_code or 0x1000
                return Fault(ax.name, code, c.error_text(code), "drive_fault")
            if self.phase in ("ack", "moving") and ax.sw & c.SW_FOLLOWING_ERROR:
                return Fault(ax.name, 0x8611, c.error_text(0x8611), "following_error")
            if self.phase in ("homing", "ack", "moving") and st != "OPERATION ENABLED":
                return Fault(ax.name, 0x1000, f"drive left OPERATION ENABLED ({st})", "state")
        stamps = [ax.position_at for ax in self.axes]
        same_sync = max(stamps) - min(stamps) < 0.5 * self.axes[0].settings.tpdo_cycle_ms / 1000.0
        if self.homed and len(self.axes) > 1 and same_sync:
            # only positions answering the same SYNC are compared, and a skew must persist
            # for skew_samples samples: a drive process that got the CPU late is not a twist
            skew = self.skew_m()
            self._skew_over = self._skew_over + 1 if skew > self.max_skew_m else 0
            if skew <= self.max_skew_m:
                self.max_skew_seen_m = max(self.max_skew_seen_m, skew)
            if self._skew_over >= self.skew_samples:
                self.max_skew_seen_m = max(self.max_skew_seen_m, skew)
                return Fault("beam", 0x8612, f"axis skew {skew * 1000:.2f} mm exceeds "
                             f"{self.max_skew_m * 1000:.2f} mm", "skew")
        if self.phase in ("homing", "ack", "moving") and time.monotonic() - self._t0 > self.move_timeout_s:
            return Fault("beam", 0x1000, f"{self.phase} not done after {self.move_timeout_s} s", "timeout")
        return None

    def step(self) -> list:
        """Advance; returns a list of ``Fault`` / ``Homed`` / ``Arrived`` events."""
        out: list = []
        if self.phase != "fault":
            f = self._detect()
            if f is not None:
                return [self._trip(f)]
        else:
            return out
        sws = [ax.sw for ax in self.axes]
        fresh = min(ax.position_at for ax in self.axes) > self._t0 + 0.001 * self.axes[0].settings.tpdo_cycle_ms
        if self.phase in ("homing", "ack") and not fresh:
            # statuswords sampled before the command was applied still show the last
            # homing's "attained" bits: wait for a SYNC sample taken after it
            return out
        if self.phase == "homing":
            if any(sw & c.SW_HOMING_ERROR for sw in sws):
                return [self._trip(Fault("beam", 0x1000, "homing error reported", "drive_fault"))]
            done = c.SW_HOMING_ATTAINED | c.SW_TARGET_REACHED
            if all(sw & done == done for sw in sws):
                for ax in self.axes:
                    ax.send_controlword(c.CW_ENABLE_OPERATION)   # bit 4 down: the pitfall
                for ax in self.axes:
                    ax.set_mode("profile_position")
                off = [p for p in self.positions_m() if abs(p) > self.arrive_window_m]
                if off:
                    return [self._trip(Fault("beam", 0x1000, f"homing not confirmed: positions "
                                             f"{self.positions_m()} m after homing", "homing"))]
                self.homed = True
                self.phase = "idle"
                out.append(Homed(self.positions_m()))
        elif self.phase == "ack":
            if all(sw & c.SW_SETPOINT_ACK for sw in sws):
                for ax in self.axes:
                    ax.release_setpoint()
                self.phase = "moving"
        elif self.phase == "moving":
            pos = self.positions_m()
            if (all(sw & c.SW_TARGET_REACHED and not sw & c.SW_SETPOINT_ACK for sw in sws)
                    and all(abs(p - self.target_m) <= self.arrive_window_m for p in pos)):
                self.phase = "idle"
                out.append(Arrived(self.target_m, pos))
        return out

    def axis_states(self) -> list[dict]:
        """Fields of one ``axis_state`` message per axis."""
        skew = self.skew_m() if self.homed and len(self.axes) > 1 else 0.0
        out = []
        for ax in self.axes:
            sw = ax.sw
            st = c.state_of(sw)
            faulted = st in ("FAULT", "FAULT REACTION ACTIVE") or (
                self.fault is not None and self.fault.axis in (ax.name, "beam"))
            code = ax.error_code if st == "FAULT" else (
                self.fault.error_code if self.fault is not None and self.fault.axis == ax.name else 0)
            out.append({
                "axis": ax.name, "position": ax.position / self.cpm,
                "velocity": ax.velocity / self.cpm,
                "target": self.target_m if self.target_m is not None else 0.0,
                "statusword": sw, "state": st, "target_reached": bool(sw & c.SW_TARGET_REACHED),
                "fault": bool(faulted), "error_code": int(code),
                "error_text": c.error_text(code) if code else "", "skew": skew,
            })
        return out


def open_beam(interface: str, channel: str, axes: list[tuple[str, int, str]], *,
              counts_per_metre: float, settings=None, **kw):
    """Connect to the bus and build the controller; returns ``(network, controller)``.

    axes: ``(name, node_id, eds_path)`` per axis. Call ``controller.boot()`` next.
    """
    import canopen
    from nodes.motion.axis import AxisSettings
    from nodes.motion.canbus import open_bus
    settings = settings or AxisSettings()
    network = canopen.Network(open_bus(interface, channel))
    objs = []
    for name, node_id, eds in axes:
        ax = Axis(name, int(node_id), eds, settings)
        network.add_node(ax)
        objs.append(ax)
    network.connect()
    # the master is the SYNC producer (CiA 301): TPDO1 of every axis answers each SYNC
    network.sync.start(settings.tpdo_cycle_ms / 1000.0)
    return network, BeamController(objs, counts_per_metre, **kw)
