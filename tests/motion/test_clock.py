"""The simulated drive's timing is the hardware's: a function of the clock, not of when the
drive process got the CPU."""

import random

import pytest

from nodes.lib import cia402 as c
from sim.drive.clock import Timeline
from sim.drive.model import DriveModel, Params

P = Params(profile_velocity=100000.0, profile_acceleration=400000.0, profile_deceleration=400000.0)
T0 = 1000.0


def enabled_timeline():
    m = DriveModel(phys=20000.0)
    for cw in (c.CW_SHUTDOWN, c.CW_SWITCH_ON, c.CW_ENABLE_OPERATION):
        m.controlword(cw, 0, P)
    m.set_mode(c.MODES["profile_position"])
    m.homed = True
    return Timeline(m, lambda: P, T0)


# a move, a second set-point during it, a quick stop: (bus time, controlword, target)
INPUTS = [
    (T0 + 0.0123, 0x3F, 60000.0),
    (T0 + 0.0311, 0x2F, 0.0),
    (T0 + 0.2017, 0x3F, 20000.0),
    (T0 + 0.2209, 0x2F, 0.0),
    (T0 + 0.4101, c.CW_QUICK_STOP, 0.0),
]
SAMPLES = [T0 + 0.02 * k for k in range(1, 35)]


def run(advance_every, lag, seed=0):
    """Frames (inputs, SYNC samples) handled up to ``lag`` s after their bus time, in bus
    order, the process waking every ``advance_every`` s (with jitter). Returns (position,
    state) per sample."""
    rng = random.Random(seed)
    tl = enabled_timeline()
    frames = sorted(
        [(t, "in", (t, cw, tg)) for t, cw, tg in INPUTS] + [(t, "sample", t) for t in SAMPLES]
    )
    events, handled = [], T0
    for t, kind, what in frames:  # frames are handled in bus order, each possibly late
        handled = max(handled, t + lag * rng.random())
        events.append((handled, kind, what))
    t = T0
    while t < T0 + 0.8:
        t += advance_every * (0.5 + rng.random())
        events.append((t, "advance", t))
    out = {}
    for _when, kind, what in sorted(events, key=lambda e: e[0]):
        if kind == "advance":
            tl.advance(what)
        elif kind == "in":
            tb, cw, tg = what
            tl.apply(tb, lambda m, cw=cw, tg=tg: m.controlword(cw, tg, P))
        else:
            out[what] = (tl.at(what).position_actual, tl.at(what).state)
    return out


def test_positions_do_not_depend_on_when_the_process_ran():
    prompt = run(advance_every=0.001, lag=0.0)
    assert max(p for p, _ in prompt.values()) > 15000  # it moved
    assert prompt[SAMPLES[-1]][1] == "SWITCH ON DISABLED"  # and quick-stopped
    for seed in range(3):
        starved = run(advance_every=0.08, lag=0.15, seed=seed)
        assert starved == prompt


def test_a_late_input_within_the_horizon_rewinds_exactly():
    a, b = enabled_timeline(), enabled_timeline()
    a.apply(T0 + 0.01, lambda m: m.controlword(0x3F, 50000.0, P))
    a.advance(T0 + 0.5)
    b.advance(T0 + 0.3)  # ran on before it heard it
    b.apply(T0 + 0.01, lambda m: m.controlword(0x3F, 50000.0, P))
    b.advance(T0 + 0.5)
    assert b.model.position_actual == a.model.position_actual
    assert b.max_input_lag_s == pytest.approx(0.29, abs=0.002) and b.late_inputs == 0


def test_an_input_beyond_the_horizon_is_counted_late():
    tl = enabled_timeline()
    tl.advance(T0 + 5.0)
    tl.apply(T0 + 1.0, lambda m: None)
    assert tl.late_inputs == 1
