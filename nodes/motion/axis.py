"""One CiA 402 beam axis seen from the master: canopen's ``BaseNode402`` with its pitfalls
handled, plus the profile-position and homing commands it lacks, all non-blocking.

Pitfalls of canopen 2.4's ``BaseNode402`` handled here:
- ``setup_pdos`` asserts ``nmt.state in 'PRE-OPERATIONAL', 'OPERATIONAL'`` (a substring test
  of a tuple typo that fails before the first heartbeat): we map the PDOs ourselves over SDO
  and call it with ``upload=False``;
- its timeouts are class constants sized for a 1 kHz SYNC: set per axis from the TPDO cycle;
- ``op_mode``'s setter logs and swallows a failed switch: ``set_mode`` raises instead;
- ``homing()`` blocks and leaves controlword bit 4 set, so the next profile-position set-point
  has no rising edge: homing here is start/poll/finish with bit 4 cleared at the end;
- there is no profile-position helper: ``command_move`` sets the target and raises the
  new-set-point bit, ``release_setpoint`` clears it after the drive acknowledged.
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import canopen
from canopen.profiles.p402 import BaseNode402

from nodes.motion import cia402 as c

log = logging.getLogger("motion.axis")

PDO_NOT_VALID = 1 << 31


class MotionError(RuntimeError):
    """A drive refused or did not confirm a command in time; the message names the axis."""


@dataclass(frozen=True)
class AxisSettings:
    """Motion parameters written to the drive over SDO, in counts and counts/s."""
    profile_velocity: int = 25000
    profile_acceleration: int = 50000
    profile_deceleration: int = 50000
    quick_stop_deceleration: int = 250000
    following_error_window: int = 2000
    following_error_timeout_ms: int = 50
    position_window: int = 5
    homing_method: int = 17
    homing_speed_switch: int = 60000
    homing_speed_zero: int = 5000
    homing_acceleration: int = 120000
    limit_min: int = 0
    limit_max: int = 0
    heartbeat_ms: int = 100
    tpdo_cycle_ms: int = 20       # SYNC period: TPDO1 (statusword, position) on every SYNC


class Axis(BaseNode402):
    """A drive on the bus; ``name`` is the beam side (``"a"``, ``"b"``)."""

    def __init__(self, name: str, node_id: int, object_dictionary, settings: AxisSettings):
        super().__init__(node_id, object_dictionary)
        self.name = name
        self.settings = settings
        cycle = settings.tpdo_cycle_ms / 1000.0
        self.TIMEOUT_CHECK_TPDO = max(0.2, 4 * cycle)
        self.TIMEOUT_SWITCH_OP_MODE = max(0.5, 6 * cycle)
        self.TIMEOUT_SWITCH_STATE_SINGLE = max(0.4, 6 * cycle)
        self.TIMEOUT_SWITCH_STATE_FINAL = max(0.8, 20 * cycle)
        self.TIMEOUT_RESET_FAULT = max(0.4, 6 * cycle)
        self.heartbeat_at: float | None = None     # monotonic time of the last heartbeat
        self.position_at = 0.0                      # monotonic time of the last TPDO1 (SYNC)
        self.bootups = 0                            # boot-up frames seen since configure()
        self.emcy_events: list[canopen.emcy.EmcyError] = []
        self._lock = threading.Lock()
        self._cw = 0
        self.configured = False

    def associate_network(self, network):
        super().associate_network(network)
        self.nmt.add_heartbeat_callback(self._on_heartbeat)
        self.emcy.add_callback(self._on_emcy)

    def _on_heartbeat(self, state: int) -> None:
        self.heartbeat_at = time.monotonic()
        if state == 0:
            self.bootups += 1

    def _on_emcy(self, err) -> None:
        with self._lock:
            self.emcy_events.append(err)

    def _on_position(self, pdo_map) -> None:
        self.position_at = time.monotonic()

    def take_emcy(self) -> list:
        with self._lock:
            ev, self.emcy_events = self.emcy_events, []
        return ev

    def heartbeat_age(self) -> float:
        return float("inf") if self.heartbeat_at is None else time.monotonic() - self.heartbeat_at

    # --- set-up (blocking, SDO) ----------------------------------------------------------
    def _write(self, index: int, sub: int, value: int) -> None:
        if index not in self.object_dictionary:
            return
        var = self.sdo[index] if sub == 0 and isinstance(
            self.object_dictionary[index], canopen.objectdictionary.ODVariable) else self.sdo[index][sub]
        var.raw = value

    def configure(self, wait_s: float = 5.0) -> None:
        """NMT pre-operational, motion parameters, PDO mapping over SDO, NMT operational."""
        if self.heartbeat_at is None:
            try:
                self.nmt.wait_for_heartbeat(wait_s)
            except canopen.nmt.NmtError:
                raise MotionError(f"axis {self.name} (node {self.id}): no heartbeat or "
                                  f"boot-up within {wait_s} s") from None
        self.nmt.state = "PRE-OPERATIONAL"
        s = self.settings
        try:
            self._write(0x1017, 0, s.heartbeat_ms)
            for index, sub, v in ((0x6081, 0, s.profile_velocity), (0x6083, 0, s.profile_acceleration),
                                  (0x6084, 0, s.profile_deceleration),
                                  (0x6085, 0, s.quick_stop_deceleration),
                                  (0x6065, 0, s.following_error_window),
                                  (0x6066, 0, s.following_error_timeout_ms),
                                  (0x6067, 0, s.position_window), (0x6098, 0, s.homing_method),
                                  (0x6099, 1, s.homing_speed_switch), (0x6099, 2, s.homing_speed_zero),
                                  (0x609A, 0, s.homing_acceleration), (0x607C, 0, 0),
                                  (0x607D, 1, s.limit_min), (0x607D, 2, s.limit_max)):
                self._write(index, sub, v)
            self._map_pdos()
        except canopen.SdoError as e:
            raise MotionError(f"axis {self.name} (node {self.id}): configuration over SDO "
                              f"failed: {e}") from None
        self.setup_pdos(upload=False)
        if self._on_position not in self.tpdo[1].callbacks:
            self.tpdo[1].add_callback(self._on_position)
        self.nmt.state = "OPERATIONAL"
        self.bootups = 0
        self.configured = True

    def _map_pdos(self) -> None:
        layout = {  # map number -> objects (index, bits)
            "tx": {1: [(0x6041, 16), (0x6064, 32)], 2: [(0x6061, 8), (0x606C, 32), (0x603F, 16)]},
            "rx": {1: [(0x6040, 16), (0x607A, 32)], 2: [(0x6060, 8)]},
        }
        for kind, maps in (("tx", self.tpdo), ("rx", self.rpdo)):
            for n, m in maps.map.items():
                if n in layout[kind]:
                    m.clear()
                    for index, bits in layout[kind][n]:
                        m.add_variable(index, 0, bits)
                    m.cob_id = m.predefined_cob_id
                    m.trans_type = 255
                    if kind == "tx" and n == 1:
                        # synchronous: every axis samples its position at the same SYNC, so the
                        # skew between them is measured, not an artefact of unaligned timers
                        m.trans_type = 1
                    elif kind == "tx":
                        m.event_timer = self.settings.tpdo_cycle_ms
                        m.inhibit_time = 20          # 2 ms between change-driven frames
                    m.enabled = True
                    m.save()
                else:
                    cob = m.com_record[1].raw
                    if not cob & PDO_NOT_VALID:
                        m.com_record[1].raw = cob | PDO_NOT_VALID
                    m.enabled = False
        self.tpdo_values.clear()
        self.tpdo_pointers.clear()
        self.rpdo_pointers.clear()

    def send_controlword(self, cw: int) -> None:
        self._cw = cw
        self.controlword = cw

    def enable(self) -> None:
        """Walk the state machine table to OPERATION ENABLED (resetting a fault on the way)."""
        end = time.monotonic() + self.TIMEOUT_SWITCH_STATE_FINAL * 3
        while True:
            self.check_statusword()
            st = c.state_of(self.statusword)
            if st == "OPERATION ENABLED":
                return
            if time.monotonic() > end:
                raise MotionError(f"axis {self.name}: stuck in {st} on the way to OPERATION "
                                  f"ENABLED (statusword 0x{self.statusword:04X})")
            cw = c.TOWARDS_ENABLED.get(st)
            if cw == c.CW_FAULT_RESET:
                self.send_controlword(0)        # the reset is a rising edge of bit 7
                self.check_statusword()
            if cw is not None:
                self.send_controlword(cw)
            self.check_statusword()

    def set_mode(self, mode: str) -> None:
        """Switch the mode of operation (``"profile_position"``, ``"homing"``) and confirm it."""
        code = c.MODES[mode]
        self.rpdo_pointers[0x6060].raw = code
        self.rpdo_pointers[0x6060].pdo_parent.transmit()
        end = time.monotonic() + self.TIMEOUT_SWITCH_OP_MODE
        while self.tpdo_values.get(0x6061) != code:
            if time.monotonic() > end:
                raise MotionError(f"axis {self.name}: mode {mode} ({code}) not confirmed, drive "
                                  f"shows {self.tpdo_values.get(0x6061)}")
            self.tpdo_pointers[0x6061].pdo_parent.wait_for_reception(self.TIMEOUT_CHECK_TPDO)

    # --- non-blocking commands -------------------------------------------------------------
    def command_move(self, target_counts: int) -> None:
        self.rpdo_pointers[0x607A].raw = int(target_counts)
        self.send_controlword(c.CW_ENABLE_OPERATION | c.CW_NEW_SETPOINT | c.CW_CHANGE_IMMEDIATELY)

    def release_setpoint(self) -> None:
        self.send_controlword(c.CW_ENABLE_OPERATION | c.CW_CHANGE_IMMEDIATELY)

    def command_home(self) -> None:
        self.send_controlword(c.CW_ENABLE_OPERATION | c.CW_HOMING_START)

    def quick_stop(self) -> None:
        try:
            self.send_controlword(c.CW_QUICK_STOP)
        except Exception as e:   # a bus error must not hide the fault being handled
            log.error("axis %s: quick stop not sent: %s", self.name, e)

    # --- readings (latest TPDO values) -----------------------------------------------------
    @property
    def sw(self) -> int:
        return int(self.tpdo_values.get(0x6041, 0))

    @property
    def position(self) -> int:
        return int(self.tpdo_values.get(0x6064, 0))

    @property
    def velocity(self) -> int:
        return int(self.tpdo_values.get(0x606C, 0))

    @property
    def error_code(self) -> int:
        return int(self.tpdo_values.get(0x603F, 0))

    @property
    def mode_display(self) -> int:
        return int(self.tpdo_values.get(0x6061, 0))
