"""Flow control of the scan: every station halted at and captured exactly once."""

from nodes.motion.scan import ScanSequencer


def test_flow_control_waits_for_capture():
    s = ScanSequencer([0.1, 0.2, 0.3])
    assert s.start() == (0, 0.1)
    assert s.arrived() == 0
    assert s.on_captured(1) is None  # foreign station: ignored
    assert s.on_captured(0) == (1, 0.2)
    s.arrived()
    assert s.on_captured(1) == (2, 0.3)
    s.arrived()
    assert s.on_captured(2) is None and s.done
    assert s.captured == [0, 1, 2]


def test_fault_while_moving_resumes_at_the_same_station():
    s = ScanSequencer([0.1, 0.2, 0.3])
    s.start()
    s.arrived()
    s.on_captured(0)  # now moving to 1
    s.pause()
    assert s.start() == (1, 0.2)  # after the reset: station 1 again, not 2


def test_fault_while_halted_does_not_halt_twice():
    s = ScanSequencer([0.1, 0.2])
    s.start()
    s.arrived()  # halted at 0, frames being taken
    s.pause()
    assert s.start() is None  # reset: wait for the capture, no second halt
    assert s.on_captured(0) == (1, 0.2)
    s.arrived()
    s.on_captured(1)
    assert s.captured == [0, 1] and s.done


def test_capture_during_fault_advances_without_moving():
    s = ScanSequencer([0.1, 0.2])
    s.start()
    s.arrived()
    s.pause()
    assert s.on_captured(0) is None  # paused: no move
    assert s.start() == (1, 0.2)
