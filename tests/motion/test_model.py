"""The simulated drive's CiA 402 behaviour, without a bus."""

import pytest

from nodes.lib import cia402 as c
from sim.drive.model import DriveModel, Params, profile_step


def enabled(phys=30000.0, p=None):
    p = p or Params()
    m = DriveModel(phys=phys)
    for cw in (c.CW_SHUTDOWN, c.CW_SWITCH_ON, c.CW_ENABLE_OPERATION):
        m.controlword(cw, 0, p)
    return m, p


def run(m, p, until, dt=0.005, t_max=30.0):
    t = 0.0
    while not until(m) and t < t_max:
        m.tick(dt, p)
        t += dt
    return t


def test_state_machine_walk_and_statusword():
    m, p = enabled()
    assert m.state == "OPERATION ENABLED"
    assert c.state_of(m.statusword) == "OPERATION ENABLED"
    m.controlword(c.CW_SWITCH_ON, 0, p)  # transition 5
    assert c.state_of(m.statusword) == "SWITCHED ON"
    m.controlword(c.CW_DISABLE_VOLTAGE, 0, p)  # transition 10
    assert c.state_of(m.statusword) == "SWITCH ON DISABLED"


def test_trapezoid_reaches_target_exactly_within_limits():
    pos, vel, vmax, acc = 0.0, 0.0, 20000.0, 50000.0
    peak, t = 0.0, 0.0
    while True:
        pos, vel, done = profile_step(pos, vel, 100000.0, vmax, acc, acc, 0.005)
        peak = max(peak, abs(vel))
        t += 0.005
        if done:
            break
    assert pos == 100000.0 and vel == 0.0
    assert peak <= vmax
    # trapezoid time: d / v + v / a = 5 s + 0.4 s
    assert t == pytest.approx(5.4, abs=0.05)


def test_homing_on_limit_switch_then_profile_move():
    m, p = enabled(phys=30000.0)
    m.set_mode(c.MODES["homing"])
    m.controlword(c.CW_ENABLE_OPERATION | c.CW_HOMING_START, 0, p)
    run(m, p, lambda m: m.homing_phase == 3)
    run(m, p, lambda m: False, t_max=0.05)
    assert m.statusword & c.SW_HOMING_ATTAINED and m.position_actual == 0
    assert abs(m.actual_phys) < 1.0  # the switch is at phys 0
    m.controlword(c.CW_ENABLE_OPERATION, 0, p)
    m.set_mode(c.MODES["profile_position"])
    m.controlword(0x3F, 45678, p)
    assert m.statusword & c.SW_SETPOINT_ACK
    m.controlword(0x2F, 0, p)
    run(m, p, lambda m: m.target_reached)
    assert m.position_actual == 45678 and m.statusword & c.SW_TARGET_REACHED


def test_software_limits_clamp_after_homing():
    m, p = enabled(phys=0.0, p=Params(limit_min=0, limit_max=50000, homing_method=35))
    m.set_mode(6)
    m.controlword(0x1F, 0, p)
    m.controlword(0x0F, 0, p)
    m.set_mode(1)
    m.controlword(0x3F, 90000, p)
    assert m.statusword & c.SW_INTERNAL_LIMIT
    m.controlword(0x2F, 0, p)
    run(m, p, lambda m: m.target_reached)
    assert m.position_actual == 50000


def test_stall_gives_following_error_fault_and_reset():
    m, p = enabled()
    m.set_mode(1)
    m.homed = True
    m.controlword(0x3F, 200000, p)
    m.stalled = True
    run(m, p, lambda m: m.state == "FAULT")
    assert m.state == "FAULT" and m.error_code == 0x8611 and 0x8611 in m.emcy_log
    m.controlword(0x0F, 0, p)
    m.controlword(c.CW_FAULT_RESET, 0, p)
    assert m.state == "FAULT"  # still stalled: the reset does not take
    m.stalled = False
    m.controlword(0, 0, p)
    m.controlword(c.CW_FAULT_RESET, 0, p)
    assert m.state == "SWITCH ON DISABLED" and m.error_code == 0


def test_quick_stop_brakes_then_switch_on_disabled():
    m, p = enabled()
    m.set_mode(1)
    m.controlword(0x3F, 10_000_000, p)
    m.controlword(0x2F, 0, p)
    run(m, p, lambda m: False, t_max=1.0)
    assert m.vel > 10000
    m.controlword(c.CW_QUICK_STOP, 0, p)
    assert m.state == "QUICK STOP ACTIVE"
    t = run(m, p, lambda m: m.state != "QUICK STOP ACTIVE")
    assert m.state == "SWITCH ON DISABLED" and m.vel == 0.0
    assert t == pytest.approx(20000 / p.quick_stop_deceleration, abs=0.02)
