"""The beam: two CiA 402 axes that carry one beam, moved in step, watched for faults.

``BeamController.step()`` is called at a fixed rate by the motion node; it never blocks
on the bus (it reads the latest TPDO values and sends RPDOs) and returns what happened.
Faults are not its job: ``FaultWatch`` (``nodes.motion.watchdog``) sees them beside the event
loop and stops the beam at once; ``step()`` hands on what it latched. Set-up and fault reset
(``boot``, ``fault_reset``) use SDO and block for a few 100 ms; a fault during a reset ends
the reset. Moves outside the software limits are refused before any frame is sent.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

from nodes.lib import cia402 as c
from nodes.motion.axis import Axis, MotionError
from nodes.motion.watchdog import Fault, FaultWatch

if TYPE_CHECKING:
    from nodes.lib.heartbeat import HeartbeatProducer

log = logging.getLogger("motion.beam")

__all__ = ["Arrived", "BeamController", "Fault", "Homed", "open_beam"]


@dataclass(frozen=True)
class Arrived:
    target_m: float
    x_measured: list[float]  # per axis, metres


@dataclass(frozen=True)
class Homed:
    x_measured: list[float]


class BeamController:
    """Two (or more) axes moved as one. Positions in metres through ``counts_per_metre``.

    ``limits_m`` (min, max): the travel the beam may be commanded to; ``sync``: the SYNC
    producer whose lock keeps the axes' set-points between the same two SYNCs;
    ``heartbeat``: the master's heartbeat, which the drives watch (0x1016).
    """

    def __init__(
        self,
        axes: list[Axis],
        counts_per_metre: float,
        *,
        max_skew_m: float = 0.002,
        resume_skew_share: float = 0.5,
        heartbeat_timeout_s: float = 0.35,
        move_timeout_s: float = 120.0,
        arrive_window_m: float = 0.0002,
        limits_m: tuple[float, float] | None = None,
        sync=None,
        heartbeat: HeartbeatProducer | None = None,
        rx_pending=lambda: False,
        on_fault=None,
    ):
        if len(axes) < 1:
            raise ValueError("a beam needs at least one axis")
        if not counts_per_metre > 0:
            raise ValueError(f"counts_per_metre must be > 0, got {counts_per_metre}")
        if not 0 <= resume_skew_share <= 1:
            raise ValueError(f"resume_skew_share must be within [0, 1], got {resume_skew_share}")
        if limits_m is not None and not limits_m[0] < limits_m[1]:
            raise ValueError(f"software limits must be (min, max) with min < max, got {limits_m}")
        self.axes = axes
        self.cpm = float(counts_per_metre)
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self.move_timeout_s = float(move_timeout_s)
        self.arrive_window_m = float(arrive_window_m)
        self.resume_max_skew_m = float(resume_skew_share) * float(max_skew_m)
        self.limits_m = tuple(limits_m) if limits_m is not None else None
        self.sync = sync
        self.heartbeat = heartbeat
        self.watch = FaultWatch(
            axes,
            counts_per_metre,
            heartbeat_timeout_s=heartbeat_timeout_s,
            max_skew_m=max_skew_m,
            rx_pending=rx_pending,
            on_fault=on_fault,
        )
        self.target_m: float | None = None
        self._t0 = 0.0  # bus time a command was sent
        # axes seen homing (statusword not "homing completed") since the homing command: in
        # homing mode a drive shows the last homing's "attained" until the new one begins
        self._homing_seen: set[str] = set()

    # the watchdog owns the phase and the homed flag: it reads them from its own thread
    phase = property(lambda self: self.watch.phase, lambda self, v: setattr(self.watch, "phase", v))
    homed = property(lambda self: self.watch.homed, lambda self, v: setattr(self.watch, "homed", v))
    fault = property(lambda self: self.watch.first)
    max_skew_seen_m = property(lambda self: self.watch.max_skew_seen_m)
    max_skew_m = property(lambda self: self.watch.max_skew_m)

    # --- set-up --------------------------------------------------------------------------
    def boot(self) -> None:
        for ax in self.axes:
            ax.configure()
        if self.limits_m is not None:
            # the drives clamp too where they can (0x607D), in their own counts
            for ax in self.axes:
                ax._write(0x607D, 1, int(round(self.limits_m[0] * self.cpm)))
                ax._write(0x607D, 2, int(round(self.limits_m[1] * self.cpm)))
        for ax in self.axes:
            ax.enable()
            ax.set_mode("profile_position")
        self.homed = False
        self.phase = "idle"
        self.watch.arm()

    def positions_m(self) -> list[float]:
        return [ax.position / self.cpm for ax in self.axes]

    def skew_m(self) -> float:
        p = self.positions_m()
        return max(p) - min(p)

    def _require_ready(self, what: str) -> None:
        if self.fault is not None:
            raise MotionError(
                f"cannot {what}: beam is faulted ({self.fault.axis}: "
                f"{self.fault.error_text}); reset first"
            )
        if self.phase != "idle":
            raise MotionError(f"cannot {what}: beam is busy ({self.phase})")

    def check_target(self, x_m: float) -> None:
        """Refuse a target outside the software limits (nothing is sent)."""
        if self.limits_m is not None and not self.limits_m[0] <= x_m <= self.limits_m[1]:
            raise MotionError(
                f"target x = {x_m:.4f} m is outside the software limits "
                f"[{self.limits_m[0]:.4f}, {self.limits_m[1]:.4f}] m"
            )

    # --- commands ------------------------------------------------------------------------
    def start_home(self) -> None:
        self._require_ready("home")
        self.homed = False
        for ax in self.axes:
            ax.set_mode("homing")
        self._t0 = time.time()
        self._homing_seen = set()
        if not self.watch.advance("idle", "homing", homed=False):
            raise MotionError("cannot home: a fault came while homing was being set up")
        for ax in self.axes:
            ax.command_home()

    def start_move(self, x_m: float) -> None:
        self.check_target(float(x_m))
        self._require_ready("move")
        if not self.homed:
            raise MotionError("cannot move: the axes are not homed")
        target = int(round(x_m * self.cpm))
        self.target_m = float(x_m)
        self._t0 = time.time()
        if not self.watch.advance("idle", "ack"):
            raise MotionError("cannot move: a fault came while the move was being set up")
        if self.sync is not None:
            with self.sync.lock:  # no SYNC between them: both start at the same SYNC
                for ax in self.axes:
                    ax.command_move(target)
        else:
            for ax in self.axes:
                ax.command_move(target)

    def stop(
        self, reason: str = "stop requested", source: str = "stop", axis: str = "beam"
    ) -> Fault:
        """Quick-stop every axis and latch a fault of ``source`` (handed on by ``step``)."""
        f = Fault(axis, 0, reason, source)
        self.watch.trip(f)
        return f

    def fault_reset(self, since: int) -> None:
        """Reset faults on every axis and re-enable; reconfigures a drive that restarted.

        ``since``: the watch's fault count when the caller took the faults it reports before
        the reset (``FaultWatch.take_counted``); any fault latched after it interrupts the
        reset.

        Raises ``MotionError`` naming the cause when an axis is not answering or a new fault
        comes during the reset (the beam then stays faulted)."""
        for ax in self.axes:
            if ax.heartbeat_age() > self.heartbeat_timeout_s:
                raise MotionError(
                    f"cannot reset: axis {ax.name} (node {ax.id}) is not answering "
                    f"(no heartbeat for {ax.heartbeat_age():.1f} s)"
                )
        w = self.watch
        # the axes this reset walks out of FAULT: those faulted now, or with a fault latched.
        # A FAULT on any other axis, or on one enabled again, is a new fault: it trips
        w.resetting = w.faulted_axes() | {
            ax.name for ax in self.axes if c.state_of(ax.sw) in c.FAULT_STATES
        }
        try:
            end = time.monotonic() + 2.0
            # let braking finish first: a drive still reacting may trip again after the reset
            while (
                any(
                    c.state_of(ax.sw) in ("QUICK STOP ACTIVE", "FAULT REACTION ACTIVE")
                    for ax in self.axes
                )
                and time.monotonic() < end
            ):
                self._interrupted(since)
                time.sleep(0.02)
            for ax in self.axes:
                if ax.bootups or not ax.configured:
                    log.warning("axis %s restarted: configuring it again, homing needed", ax.name)
                    ax.configure()
                    self.homed = False
                    self._interrupted(since)
            w.arm()
            # (the EMCYs are the watch's: one taken here unread would be a new fault lost)
            for ax in self.axes:
                ax.clear_trip()
            for ax in self.axes:
                ax.enable()
                w.resetting = w.resetting - {ax.name}
                self._interrupted(since)
                ax.set_mode("profile_position")
                self._interrupted(since)
        except Exception:
            for ax in self.axes:
                ax.quick_stop()
            self._interrupted(since)  # a new fault is the cause: name it
            raise
        finally:
            w.resetting = frozenset()
        if self.homed and len(self.axes) > 1:
            # the axes stopped apart (one tripped, the other was quick-stopped after it). A
            # move carries that skew and adds its own, which the watchdog bounds by
            # max_skew: past resume_skew_share of it the beam is squared again by homing both
            skew = self.skew_m()
            if skew > self.resume_max_skew_m:
                log.warning(
                    "beam stopped with %.3f mm skew (more than %.3f mm): homing needed",
                    skew * 1000,
                    self.resume_max_skew_m * 1000,
                )
                self.homed = False
            else:
                log.info("beam stopped with %.3f mm skew: moving on without homing", skew * 1000)
        late = w.clear(since)
        if late is not None:
            self._interrupted(since)

    def _interrupted(self, since: int) -> None:
        """Raise if a fault was latched since the reset began (the loop publishes it)."""
        w = self.watch
        if w.count > since:
            for ax in self.axes:
                ax.quick_stop()
            f = w.latest()
            assert f is not None  # count > since: trip() latched one
            raise MotionError(
                f"reset interrupted by a new fault on {f.axis}: 0x{f.error_code:04X} "
                f"{f.error_text} ({f.source})"
            )

    # --- the cyclic step -----------------------------------------------------------------
    def step(self) -> list:
        """Advance; returns a list of ``Fault`` / ``Homed`` / ``Arrived`` events."""
        faults = self.watch.take()
        if faults:
            return faults
        out: list = []
        if (
            self.phase in ("homing", "ack", "moving")
            and time.time() - self._t0 > self.move_timeout_s
        ):
            self.stop(f"{self.phase} not done after {self.move_timeout_s} s", "timeout")
            return self.watch.take()
        if self.phase == "fault" or self.fault is not None:
            return out
        sws = [ax.sw for ax in self.axes]
        fresh = min(ax.sample_t for ax in self.axes) > self._t0
        if self.phase in ("homing", "ack") and not fresh:
            # a statusword sampled before the command was sent answers the one before it
            return out
        if self.phase == "homing":
            if any(sw & c.SW_HOMING_ERROR for sw in sws):
                self.stop("homing error reported", "homing")
                return self.watch.take()
            done = c.SW_HOMING_ATTAINED | c.SW_TARGET_REACHED
            self._homing_seen.update(
                ax.name for ax, sw in zip(self.axes, sws, strict=True) if sw & done != done
            )
            # a sample after the command can still answer a SYNC the drive handled before it
            # (or, with synchronous RPDOs, before it applied it): "completed" counts from an
            # axis seen homing, or standing at home already (a homing done within a cycle)
            begun = all(
                ax.name in self._homing_seen or abs(p) <= self.arrive_window_m
                for ax, p in zip(self.axes, self.positions_m(), strict=True)
            )
            if begun and all(sw & done == done for sw in sws):
                try:
                    for ax in self.axes:
                        ax.send_controlword(c.CW_ENABLE_OPERATION)  # bit 4 down: the pitfall
                    for ax in self.axes:
                        ax.set_mode("profile_position")
                except MotionError:
                    return self.watch.take()  # a fault came meanwhile: it stopped the beam
                off = [p for p in self.positions_m() if abs(p) > self.arrive_window_m]
                if off:
                    self.stop(
                        f"homing not confirmed: positions {self.positions_m()} m after homing",
                        "homing",
                    )
                    return self.watch.take()
                if self.watch.advance("homing", "idle", homed=True):
                    out.append(Homed(self.positions_m()))
        elif self.phase == "ack":
            if all(sw & c.SW_SETPOINT_ACK for sw in sws):
                for ax in self.axes:
                    ax.release_setpoint()
                self.watch.advance("ack", "moving")
        elif self.phase == "moving" and (target := self.target_m) is not None:
            pos = self.positions_m()
            if all(sw & c.SW_TARGET_REACHED and not sw & c.SW_SETPOINT_ACK for sw in sws) and all(
                abs(p - target) <= self.arrive_window_m for p in pos
            ):
                if self.watch.advance("moving", "idle"):
                    out.append(Arrived(target, pos))
        return out + self.watch.take()

    def axis_state(self) -> dict:
        """Fields of the ``axis_state`` message: every axis in one (``messages.types``)."""
        skew = self.skew_m() if self.homed and len(self.axes) > 1 else 0.0
        out = []
        for ax in self.axes:
            sw = ax.sw
            st = c.state_of(sw)
            faulted = st in c.FAULT_STATES or (
                self.fault is not None and self.fault.axis in (ax.name, "beam")
            )
            code = (
                ax.error_code
                if st == "FAULT"
                else (
                    self.fault.error_code
                    if self.fault is not None and self.fault.axis == ax.name
                    else 0
                )
            )
            out.append(
                {
                    "axis": ax.name,
                    "position": ax.position / self.cpm,
                    "velocity": ax.velocity / self.cpm,
                    "statusword": sw,
                    "state": st,
                    "target_reached": bool(sw & c.SW_TARGET_REACHED),
                    "fault": bool(faulted),
                    "error_code": int(code),
                    "error_text": c.error_text(code) if code else "",
                }
            )
        target = self.target_m if self.target_m is not None else 0.0
        return {"axes": out, "target": target, "skew": skew}


def open_beam(
    interface: str,
    channel: str,
    axes: list[tuple[str, int, str]],
    *,
    counts_per_metre: float,
    settings=None,
    **kw,
):
    """Connect to the bus and build the controller; returns ``(network, controller)``.

    axes: ``(name, node_id, eds_path)`` per axis. Call ``controller.boot()`` next.
    """
    import canopen

    from nodes.lib.canbus import RxGate, open_bus
    from nodes.motion.axis import AxisSettings
    from nodes.motion.sync import SyncProducer

    settings = settings or AxisSettings()
    network = canopen.Network(open_bus(interface, channel))
    objs = []
    for name, node_id, eds in axes:
        ax = Axis(name, int(node_id), eds, settings)
        network.add_node(ax)
        objs.append(ax)
    for ax in objs:
        ax.check_dictionary()  # an unusable EDS is refused before the bus is touched
    network.connect()
    gate = RxGate(network)
    from nodes.lib.heartbeat import HeartbeatProducer

    # the drives watch the master's heartbeat (0x1016): if this process dies, they stop
    heartbeat = HeartbeatProducer(
        network.send_message, lambda: 0x05, settings.heartbeat_ms, settings.master_id
    )
    # the master is the SYNC producer (CiA 301): TPDO1 of every axis answers each SYNC
    sync = SyncProducer(network, settings.tpdo_cycle_ms / 1000.0).start()
    for ax in objs:
        ax.sync = sync
    return network, BeamController(
        objs, counts_per_metre, sync=sync, heartbeat=heartbeat, rx_pending=gate.pending, **kw
    )
