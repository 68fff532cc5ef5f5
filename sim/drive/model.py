"""A CiA 402 servo axis without the bus: device state machine, profile position, homing,
software limits, following error, quick stop, faults. Positions are in counts (the drive's
position units), velocities counts/s, accelerations counts/s^2, time in seconds.

The physical axis has its negative limit switch at ``phys = 0``. The encoder is incremental:
at power-on the position actual value reads 0 wherever the axis stands, and only homing
relates it to the switch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from nodes.lib import cia402 as c


@dataclass
class Params:
    """The object-dictionary values the motion depends on (read each tick)."""

    profile_velocity: float = 20000.0  # 0x6081
    profile_acceleration: float = 50000.0  # 0x6083
    profile_deceleration: float = 50000.0  # 0x6084
    quick_stop_deceleration: float = 200000.0  # 0x6085
    quick_stop_option: int = 2  # 0x605A
    limit_min: int = 0  # 0x607D:1
    limit_max: int = 0  # 0x607D:2 (min == max: limits off)
    following_error_window: int = 2000  # 0x6065
    following_error_timeout_ms: int = 50  # 0x6066
    position_window: int = 5  # 0x6067
    homing_method: int = 17  # 0x6098
    homing_speed_switch: float = 50000.0  # 0x6099:1
    homing_speed_zero: float = 5000.0  # 0x6099:2
    homing_acceleration: float = 100000.0  # 0x609A
    home_offset: int = 0  # 0x607C


def profile_step(
    pos: float, vel: float, target: float, vmax: float, acc: float, dec: float, dt: float
) -> tuple[float, float, bool]:
    """One step of a trapezoidal move towards ``target``; returns (pos, vel, arrived).

    The speed rises at ``acc`` up to ``vmax`` and falls at ``dec`` so as to stop on the
    target (the square-root braking curve); a velocity away from the target is first braked.
    """
    d = target - pos
    if d == 0.0 and abs(vel) <= dec * dt:
        return target, 0.0, True
    s = 1.0 if d > 0 else -1.0
    v = vel * s  # speed towards the target
    v_new = min(v + (acc if v >= 0 else dec) * dt, vmax, math.sqrt(2.0 * dec * abs(d)))
    v_new = max(v_new, v - dec * dt * 1.5)  # braking curve may ask a little more than dec
    step = 0.5 * (v + v_new) * dt
    if v_new >= 0 and step >= abs(d):
        return target, 0.0, True
    return pos + s * step, s * v_new, False


def brake_step(vel: float, dec: float, dt: float) -> float:
    """The velocity after braking at ``dec`` for ``dt`` (never reversing)."""
    if vel > 0:
        return max(0.0, vel - dec * dt)
    return min(0.0, vel + dec * dt)


@dataclass
class DriveModel:
    phys: float = 0.0  # counts from the negative limit switch
    lag_s: float = 0.0005  # position loop lag: following error = velocity * lag
    supported_modes: int = 0x21  # bits of 0x6502: profile position, homing
    state: str = "SWITCH ON DISABLED"
    mode: int = 0  # 0x6061
    zero: float = field(default=0.0)  # phys where actual reads 0
    demand: float = 0.0  # demand position, counts (actual frame)
    vel: float = 0.0  # demand velocity
    actual_phys: float = 0.0
    target: float = 0.0
    moving: bool = False
    halted: bool = False
    setpoint_ack: bool = False
    target_reached: bool = True
    limit_active: bool = False
    homing_phase: int = 0  # 0 idle, 1 search switch, 2 search zero, 3 done
    homing_error: bool = False
    homed: bool = False
    fe_since: float | None = None
    error_code: int = 0
    stalled: bool = False  # injected: the motor no longer follows (following error)
    t: float = 0.0
    last_cw: int = 0
    # every EMCY the drive raised, in order (0 = error reset): append-only, so that a sender
    # that remembers how many it sent never sends one twice, even after a replay
    emcy_log: list[int] = field(default_factory=list)

    def __post_init__(self):
        self.zero = self.phys
        self.actual_phys = self.phys

    # --- readings -------------------------------------------------------------------
    @property
    def position_actual(self) -> int:
        return int(round(self.actual_phys - self.zero))

    @property
    def velocity_actual(self) -> int:
        return int(round(self.vel)) if not self.stalled else 0

    @property
    def following_error(self) -> int:
        return int(round(self.actual_phys - (self.demand + self.zero)))

    @property
    def statusword(self) -> int:
        sw = c.STATE_BITS[self.state] | c.SW_REMOTE
        if self.mode == c.MODES["homing"]:
            if self.homing_phase == 3:
                sw |= c.SW_HOMING_ATTAINED | c.SW_TARGET_REACHED
            if self.homing_error:
                sw |= c.SW_HOMING_ERROR
        else:
            if self.target_reached:
                sw |= c.SW_TARGET_REACHED
            if self.setpoint_ack:
                sw |= c.SW_SETPOINT_ACK
            if self.fe_since is not None:
                sw |= c.SW_FOLLOWING_ERROR
        if self.limit_active:
            sw |= c.SW_INTERNAL_LIMIT
        return sw

    # --- inputs ---------------------------------------------------------------------
    def set_mode(self, mode: int) -> None:
        bit = {1: 0x01, 3: 0x04, 6: 0x20}.get(mode, 0)
        if mode == 0 or self.supported_modes & bit:
            self.mode = mode

    def fault(self, code: int) -> None:
        """Enter FAULT REACTION ACTIVE with ``code`` (sends the EMCY)."""
        if self.state in ("FAULT", "FAULT REACTION ACTIVE"):
            return
        self.error_code = code
        self.emcy_log.append(code)
        powered = self.state in ("OPERATION ENABLED", "QUICK STOP ACTIVE")
        self.state = "FAULT REACTION ACTIVE" if powered else "FAULT"
        self.moving = False
        self.homing_phase = 0 if self.homing_phase != 3 else 3

    def bump(self, counts: float) -> None:
        """The axis pushed by ``counts`` where it stands, its encoder following, and held
        there by the drive (a carriage knocked, a belt that jumped a tooth): no fault, a new
        position."""
        self.actual_phys += counts
        if self.state in ("OPERATION ENABLED", "QUICK STOP ACTIVE", "FAULT REACTION ACTIVE"):
            self._hold()
        else:
            self.demand = self.actual_phys - self.zero

    def controlword(self, cw: int, target: float, p: Params) -> None:
        """Apply a controlword written by the master (edges detected against the last one)."""
        rising = cw & ~self.last_cw
        self.last_cw = cw
        if self.state == "FAULT":
            if rising & c.CW_FAULT_RESET and not self.stalled:
                self.state = "SWITCH ON DISABLED"
                self.error_code = 0
                self.fe_since = None
                self.emcy_log.append(0)
            return
        if self.state == "FAULT REACTION ACTIVE":
            return
        cmd = c.command_of(cw)
        new = c.DRIVE_TRANSITIONS.get((self.state, cmd))
        if new is not None:
            if new == "OPERATION ENABLED" and self.state != "QUICK STOP ACTIVE":
                self._hold()
            self.state = new
            if new != "OPERATION ENABLED" and new != "QUICK STOP ACTIVE":
                self._hold()
        if self.state != "OPERATION ENABLED":
            return
        self.halted = bool(cw & c.CW_HALT)
        if self.mode == c.MODES["profile_position"]:
            if rising & c.CW_NEW_SETPOINT:
                goal = float(target) + (self.target if cw & c.CW_RELATIVE else 0.0)
                self.limit_active = False
                if p.limit_min < p.limit_max and self.homed:
                    if not p.limit_min <= goal <= p.limit_max:
                        self.limit_active = True
                        goal = min(max(goal, p.limit_min), p.limit_max)
                self.target = goal
                self.moving = True
                self.target_reached = False
                self.setpoint_ack = True
            elif not cw & c.CW_NEW_SETPOINT:
                self.setpoint_ack = False
        elif self.mode == c.MODES["homing"]:
            if rising & c.CW_HOMING_START:
                self.homing_error = False
                if p.homing_method in (35, 37):
                    self._set_home(self.actual_phys, p)
                elif p.homing_method in (17,):
                    self.homing_phase = 1
                else:
                    self.homing_error = True

    def _hold(self) -> None:
        """Power stage enabled on the spot: the demand is where the axis stands."""
        self.demand = self.actual_phys - self.zero
        self.target = self.demand
        self.vel = 0.0
        self.moving = False
        self.target_reached = True

    def _set_home(self, phys_home: float, p: Params) -> None:
        demand_phys = self.demand + self.zero
        self.zero = phys_home - p.home_offset
        self.demand = demand_phys - self.zero
        self.target = self.demand
        self.homing_phase = 3
        self.homed = True

    # --- time -----------------------------------------------------------------------
    def tick(self, dt: float, p: Params) -> None:
        """Advance the axis by ``dt`` seconds."""
        self.t += dt
        if self.stalled and (
            self.state in ("FAULT", "SWITCH ON DISABLED")
            or self.state == "QUICK STOP ACTIVE"
            and self.vel == 0.0
        ):
            self.stalled = False  # the obstruction is gone once the axis stopped
        st = self.state
        if st == "OPERATION ENABLED":
            self._run(dt, p)
        elif st in ("QUICK STOP ACTIVE", "FAULT REACTION ACTIVE"):
            self.vel = brake_step(self.vel, p.quick_stop_deceleration, dt)
            self.demand += self.vel * dt
            if self.vel == 0.0:
                if st == "FAULT REACTION ACTIVE":
                    self.state = "FAULT"
                elif p.quick_stop_option in (0, 1, 2, 3, 4):
                    self.state = "SWITCH ON DISABLED"
        if self.state in ("OPERATION ENABLED", "QUICK STOP ACTIVE", "FAULT REACTION ACTIVE"):
            if not self.stalled:
                # first-order position loop: the motor trails the demand
                goal = self.demand + self.zero
                a = 1.0 - math.exp(-dt / self.lag_s) if self.lag_s > 0 else 1.0
                self.actual_phys += (goal - self.actual_phys) * a
                if abs(goal - self.actual_phys) < 0.5 and self.vel == 0.0:
                    self.actual_phys = goal
            self._check_following_error(p)
        else:
            self.vel = 0.0

    def _run(self, dt: float, p: Params) -> None:
        if self.mode == c.MODES["homing"] and self.homing_phase in (1, 2):
            ph = self.demand + self.zero
            if self.homing_phase == 1:
                self.vel = max(self.vel - p.homing_acceleration * dt, -p.homing_speed_switch)
                self.demand += self.vel * dt
                if self.actual_phys <= 0.0:
                    self.homing_phase = 2
            else:
                goal = 0.0 - self.zero  # the switch edge, in the actual frame
                self.demand, self.vel, arrived = profile_step(
                    ph - self.zero,
                    self.vel,
                    goal,
                    p.homing_speed_zero,
                    p.homing_acceleration,
                    p.homing_acceleration,
                    dt,
                )
                if arrived:
                    self._set_home(0.0, p)
            return
        if self.mode != c.MODES["profile_position"]:
            self.vel = brake_step(self.vel, p.profile_deceleration, dt)
            self.demand += self.vel * dt
            return
        if self.halted:
            self.vel = brake_step(self.vel, p.profile_deceleration, dt)
            self.demand += self.vel * dt
            self.target_reached = self.vel == 0.0
            return
        if self.moving:
            self.demand, self.vel, arrived = profile_step(
                self.demand,
                self.vel,
                self.target,
                p.profile_velocity,
                p.profile_acceleration,
                p.profile_deceleration,
                dt,
            )
            if arrived:
                self.moving = False
        if not self.moving:
            self.target_reached = abs(self.position_actual - self.target) <= p.position_window

    def _check_following_error(self, p: Params) -> None:
        if abs(self.following_error) > p.following_error_window:
            if self.fe_since is None:
                self.fe_since = self.t
            elif (self.t - self.fe_since) * 1000.0 >= p.following_error_timeout_ms:
                self.fault(0x8611)
        else:
            self.fe_since = None
