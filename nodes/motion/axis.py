"""One CiA 402 beam axis seen from the master: canopen's ``BaseNode402`` with its pitfalls
handled, plus the profile-position and homing commands it lacks, all non-blocking.

Pitfalls of canopen 2.4's ``BaseNode402`` handled here:
- ``setup_pdos`` asserts ``nmt.state in 'PRE-OPERATIONAL', 'OPERATIONAL'`` (a substring test
  of a tuple typo that fails before the first heartbeat): we map the PDOs ourselves over SDO
  and call it with ``upload=False``;
- its timeouts are class constants in seconds sized for a 1 kHz SYNC: the waits here are
  counted in SYNC cycles instead (``wait_sample``, ``enable``, ``set_mode``);
- ``op_mode``'s setter logs and swallows a failed switch: ``set_mode`` raises instead;
- ``homing()`` blocks and leaves controlword bit 4 set, so the next profile-position set-point
  has no rising edge: homing here is start/poll/finish with bit 4 cleared at the end;
- there is no profile-position helper: ``command_move`` sets the target and raises the
  new-set-point bit, ``release_setpoint`` clears it after the drive acknowledged.

The PDO layout is written explicitly (``PDO_ROLES``): state-machine commands and the mode
go at once (asynchronous RPDOs), set-points synchronously (applied by every drive at the
next SYNC, so that the axes of a beam start together whatever the master's timing), and the
statusword and position answer every SYNC. What an EDS lacks is handled at ``configure``:
a missing mandatory object refuses the drive naming it; a missing optional one is logged
with the fallback taken.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, cast

import canopen
from canopen.pdo.base import PdoMap, PdoVariable
from canopen.profiles.p402 import BaseNode402

from nodes.lib import cia402 as c

if TYPE_CHECKING:
    from nodes.motion.sync import SyncProducer

log = logging.getLogger("motion.axis")


def _mapped(pointers: Mapping[int, object], index: int) -> tuple[PdoVariable, PdoMap]:
    """The PDO variable of object ``index`` and its PDO, from BaseNode402's ``rpdo_pointers``
    or ``tpdo_pointers`` (canopen annotates their values as PdoMap: they are variables)."""
    var = cast(PdoVariable, pointers[index])
    if var.pdo_parent is None:
        raise MotionError(f"0x{index:04X} is in no PDO")
    return var, var.pdo_parent


PDO_NOT_VALID = 1 << 31

# the PDOs the beam needs, by role: (kind, objects as (index, bits, required), transmission).
# "async" is 255 (RPDO: applied at once; TPDO: on change and on its event timer), "sync" is 1
# (RPDO: applied at the next SYNC; TPDO: every SYNC). Each role takes the lowest-numbered free
# PDO of its kind with mapping room for its required objects; optional objects go in while
# there is room. A role whose required objects are not PDO-mappable falls back to SDO.
PDO_ROLES = {
    "command": ("rx", [(0x6040, 16, True)], "async"),  # state machine, quick stop
    "mode": ("rx", [(0x6060, 8, True)], "async"),  # mode of operation
    "setpoint": ("rx", [(0x6040, 16, True), (0x607A, 32, True)], "sync"),  # set-points
    "sample": ("tx", [(0x6041, 16, True), (0x6064, 32, True)], "sync"),  # state, position
    "status": ("tx", [(0x6061, 8, True), (0x603F, 16, False), (0x606C, 32, False)], "async"),
}
SDO_FALLBACK_ROLES = ("mode", "status")  # rare, not time-critical: SDO will do
# objects without which the beam cannot run: (index, what it is)
MANDATORY = {
    0x6040: "controlword",
    0x6041: "statusword",
    0x6060: "modes of operation",
    0x6061: "modes of operation display",
    0x6064: "position actual value",
    0x607A: "target position",
    0x6081: "profile velocity",
    0x6083: "profile acceleration",
    0x6098: "homing method",
    0x1017: "producer heartbeat time",
}
# optional objects and what the node does without them
FALLBACK = {
    0x6084: "profile deceleration: the drive brakes at its own default",
    0x6085: "quick stop deceleration: the drive's own",
    0x6065: "following error window: the drive's own (the node still checks the skew)",
    0x6066: "following error time out: the drive's own",
    0x6067: "position window: the drive's own",
    0x6099: "homing speeds: the drive's own",
    0x609A: "homing acceleration: the drive's own",
    0x607C: "home offset: the drive's own",
    0x607D: "software position limit: enforced by the node only",
    0x606C: "velocity actual value: not reported",
    0x603F: "error code: the EMCY code is reported instead",
    0x1016: "consumer heartbeat time: the drive will not stop by itself if the master dies",
}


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
    tpdo_cycle_ms: int = 20  # SYNC period: TPDO1 (statusword, position) on every SYNC
    master_id: int = 0x7F  # the master's node id: its heartbeat, watched by each drive
    master_timeout_ms: int = 500  # a drive that hears no master heartbeat this long faults


class Axis(BaseNode402):
    """A drive on the bus; ``name`` is the beam side (``"a"``, ``"b"``).

    Readings come from the bus thread: ``sample_t`` is the bus time (wall clock, the frame's
    timestamp) of the latest TPDO1, ``heartbeat_t`` that of the latest heartbeat. Commands may
    come from the event loop and from the fault watchdog at once: every RPDO is composed and
    sent under one lock, and after ``quick_stop`` no set-point leaves until ``clear_trip``.
    """

    def __init__(self, name: str, node_id: int, object_dictionary, settings: AxisSettings):
        super().__init__(node_id, object_dictionary)
        self.name = name
        self.settings = settings
        self.sync: SyncProducer | None = None  # the SYNC producer (set by open_beam)
        self.heartbeat_t: float | None = None  # bus time of the last heartbeat
        self.heartbeat_state: int | None = None
        self.sample_t = 0.0  # bus time of the last TPDO1 (its SYNC)
        self.bootups = 0  # boot-up frames seen since configure()
        self.emcy_events: list[canopen.emcy.EmcyError] = []
        self.listeners: list = []  # fn(axis, what) on heartbeat/emcy/sample
        self.tripped = False
        self._lock = threading.Lock()
        self._tx = threading.RLock()
        self._cw = 0
        self.configured = False
        self.absent: list[int] = []  # optional objects this drive lacks
        self._checked = False

    def associate_network(self, network):
        super().associate_network(network)
        network.subscribe(0x700 + self.id, self._on_heartbeat_frame)
        self.emcy.add_callback(self._on_emcy)

    def _tell(self, what: str) -> None:
        for fn in self.listeners:
            fn(self, what)

    def _on_heartbeat_frame(self, can_id, data, timestamp) -> None:
        if not data:
            return
        self.heartbeat_t = timestamp or time.time()
        self.heartbeat_state = data[0] & 0x7F
        if self.heartbeat_state == 0:
            self.bootups += 1
        self._tell("heartbeat")

    def _on_emcy(self, err) -> None:
        with self._lock:
            self.emcy_events.append(err)
        self._tell("emcy")

    def _on_position(self, pdo_map) -> None:
        self.sample_t = pdo_map.timestamp or time.time()
        self._tell("sample")

    def take_emcy(self) -> list:
        with self._lock:
            ev, self.emcy_events = self.emcy_events, []
        return ev

    def heartbeat_age(self) -> float:
        """Seconds since the last heartbeat was on the bus (inf before the first)."""
        return float("inf") if self.heartbeat_t is None else time.time() - self.heartbeat_t

    # --- set-up (blocking, SDO) ----------------------------------------------------------
    def check_dictionary(self) -> None:
        """Refuse a drive whose EDS lacks what the beam needs (naming the object); note the
        optional objects it lacks and the fallback (logged once)."""
        od = self.object_dictionary
        missing = [f"0x{i:04X} {what}" for i, what in MANDATORY.items() if i not in od]
        if missing:
            raise MotionError(
                f"axis {self.name} (node {self.id}): the drive's EDS lacks "
                f"{', '.join(missing)}: not usable as a beam axis"
            )
        self.layout = self._plan_pdos()
        modes_supported = od.get(0x6502)
        if isinstance(modes_supported, canopen.objectdictionary.ODVariable):
            modes = modes_supported.default or 0
            if modes and not (modes & 0x01 and modes & 0x20):
                raise MotionError(
                    f"axis {self.name} (node {self.id}): supported drive modes "
                    f"0x6502 = 0x{modes:X} lack profile position or homing"
                )
        if not self._checked:
            self.absent = [i for i in FALLBACK if i not in od]
            for i in self.absent:
                log.warning(
                    "axis %s (node %d): EDS has no 0x%04X %s", self.name, self.id, i, FALLBACK[i]
                )
            self._checked = True

    def _mappable(self, index: int) -> bool:
        od = self.object_dictionary
        return index in od and bool(getattr(od[index], "pdo_mappable", True))

    def _pdo_room(self, kind: str) -> dict[int, int]:
        """PDO number -> mapping entries the EDS gives it, for the PDOs it has."""
        base = 0x1600 if kind == "rx" else 0x1A00
        room = {}
        for n in range(1, 513):
            comm, mapping = base - 0x200 + n - 1, base + n - 1
            if comm not in self.object_dictionary or mapping not in self.object_dictionary:
                if n > 8:
                    break
                continue
            entries = self.object_dictionary[mapping]
            if isinstance(entries, canopen.objectdictionary.ODVariable):
                room[n] = 0
            else:
                room[n] = max(0, len(entries.subindices) - 1)
        return room

    def _plan_pdos(self) -> dict[str, tuple[int, list[tuple[int, int]], str]]:
        """Role -> (PDO number, objects, transmission) for this drive's EDS; refuses (naming
        what is missing) when a time-critical role cannot be mapped."""
        free = {"rx": self._pdo_room("rx"), "tx": self._pdo_room("tx")}
        plan = {}
        for role, (kind, objs, trans) in PDO_ROLES.items():
            required = [(i, b) for i, b, req in objs if req]
            unmappable = [i for i, _ in required if not self._mappable(i)]
            if unmappable:
                if role in SDO_FALLBACK_ROLES:
                    log.warning(
                        "axis %s (node %d): 0x%04X is not PDO-mappable: %s over SDO",
                        self.name,
                        self.id,
                        unmappable[0],
                        role,
                    )
                    continue
                raise MotionError(
                    f"axis {self.name} (node {self.id}): 0x{unmappable[0]:04X} is not "
                    f"PDO-mappable in the drive's EDS (the {role} PDO needs it)"
                )
            fits = [n for n, room in sorted(free[kind].items()) if room >= len(required)]
            if not fits:
                raise MotionError(
                    f"axis {self.name} (node {self.id}): no free {kind.upper()}PDO with room for "
                    f"{len(required)} objects ({', '.join(f'0x{i:04X}' for i, _ in required)}) for "
                    f"the {role} PDO; the EDS has {kind.upper()}PDOs with "
                    f"{sorted(free[kind].values())} entries"
                )
            n = fits[0]
            room = free[kind].pop(n)
            chosen = list(required)
            for i, b, req in objs:
                if (
                    not req
                    and self._mappable(i)
                    and len(chosen) < room
                    and sum(bb for _, bb in chosen) + b <= 64
                ):
                    chosen.append((i, b))
            plan[role] = (n, chosen, trans)
        return plan

    def _has(self, index: int, sub: int = 0) -> bool:
        od = self.object_dictionary
        if index not in od:
            return False
        obj = od[index]
        return isinstance(obj, canopen.objectdictionary.ODVariable) or sub in obj

    def _write(self, index: int, sub: int, value: int) -> None:
        if not self._has(index, sub):
            return
        var = (
            self.sdo[index]
            if sub == 0
            and isinstance(self.object_dictionary[index], canopen.objectdictionary.ODVariable)
            else self.sdo[index][sub]
        )
        var.raw = value

    def configure(self, wait_s: float = 5.0) -> None:
        """NMT pre-operational, motion parameters, PDO mapping over SDO, NMT operational."""
        self.check_dictionary()
        if self.heartbeat_t is None:
            end = time.monotonic() + wait_s
            while self.heartbeat_t is None:
                if time.monotonic() > end:
                    raise MotionError(
                        f"axis {self.name} (node {self.id}): no heartbeat or "
                        f"boot-up within {wait_s} s"
                    )
                time.sleep(0.02)
        self.nmt.state = "PRE-OPERATIONAL"
        s = self.settings
        try:
            self._write(0x1017, 0, s.heartbeat_ms)
            self._write(0x1016, 1, (s.master_id << 16) | s.master_timeout_ms)
            for index, sub, v in (
                (0x6081, 0, s.profile_velocity),
                (0x6083, 0, s.profile_acceleration),
                (0x6084, 0, s.profile_deceleration),
                (0x6085, 0, s.quick_stop_deceleration),
                (0x6065, 0, s.following_error_window),
                (0x6066, 0, s.following_error_timeout_ms),
                (0x6067, 0, s.position_window),
                (0x6098, 0, s.homing_method),
                (0x6099, 1, s.homing_speed_switch),
                (0x6099, 2, s.homing_speed_zero),
                (0x609A, 0, s.homing_acceleration),
                (0x607C, 0, 0),
                (0x607D, 1, s.limit_min),
                (0x607D, 2, s.limit_max),
            ):
                self._write(index, sub, v)
            self._map_pdos()
        except (canopen.SdoAbortedError, canopen.SdoCommunicationError) as e:
            raise MotionError(
                f"axis {self.name} (node {self.id}): configuration over SDO failed: {e}"
            ) from None
        self.setup_pdos(upload=False)
        sample = self.tpdo[self.layout["sample"][0]]
        if self._on_position not in sample.callbacks:
            sample.add_callback(self._on_position)
        self.nmt.state = "OPERATIONAL"
        self.bootups = 0
        self.configured = True

    def _trans_type(self, com, wanted: str) -> int:
        """The transmission type for ``wanted`` that the EDS's range for sub 2 admits."""
        code = 255 if wanted == "async" else 1
        var = com[2].od
        lo, hi = getattr(var, "min", None), getattr(var, "max", None)
        if (lo is not None and code < lo) or (hi is not None and code > hi):
            other = 1 if code == 255 else 255
            if (lo is None or other >= lo) and (hi is None or other <= hi):
                log.warning(
                    "axis %s: %s admits transmission types %s..%s: using %d instead of %d",
                    self.name,
                    var.name,
                    lo,
                    hi,
                    other,
                    code,
                )
                return other
            raise MotionError(
                f"axis {self.name}: {var.name} admits no usable transmission type ({lo}..{hi})"
            )
        return code

    def _map_pdos(self) -> None:
        used = {
            (PDO_ROLES[role][0], n): (objs, trans) for role, (n, objs, trans) in self.layout.items()
        }
        for kind, maps in (("tx", self.tpdo), ("rx", self.rpdo)):
            for n, m in maps.items():
                layout = used.get((kind, n))
                if layout is None:
                    cob = m.com_record[1].raw
                    if not cob & PDO_NOT_VALID:
                        m.com_record[1].raw = cob | PDO_NOT_VALID
                    m.enabled = False
                    continue
                objs, wanted = layout
                m.clear()
                for index, bits in objs:
                    m.add_variable(index, 0, bits)
                m.cob_id = m.predefined_cob_id
                m.trans_type = self._trans_type(m.com_record, wanted)
                m.event_timer = None
                m.inhibit_time = None
                if kind == "tx" and m.trans_type == 255:
                    if self._has(m.com_record.od.index, 5):
                        m.event_timer = self.settings.tpdo_cycle_ms
                    if self._has(m.com_record.od.index, 3):
                        m.inhibit_time = 20  # 2 ms between change-driven frames
                m.enabled = True
                m.save()
        self.tpdo_values.clear()
        self.tpdo_pointers.clear()
        self.rpdo_pointers.clear()

    def send_controlword(self, cw: int, *, stopping: bool = False) -> None:
        """A state-machine command, sent at once (the command RPDO). Refused after a quick
        stop until ``clear_trip`` (an enable would take the drive out of QUICK STOP ACTIVE)."""
        with self._tx:
            if self.tripped and not stopping:
                raise MotionError(f"axis {self.name}: quick-stopped, reset first")
            self._cw = cw
            self.controlword = cw

    # Waits for the drive are counted in SYNC cycles this master sent, not in seconds: when
    # the master's own process is late, it sent fewer SYNCs and the drive had fewer chances
    # to answer, so the master's lateness never passes for the drive's.
    ANSWER_CYCLES = 10  # a statusword answering a SYNC sent after the request
    ENABLE_CYCLES = 60  # the whole walk to OPERATION ENABLED
    MODE_CYCLES = 25  # the mode of operation confirmed

    def _cycles(self) -> int:
        return self.sync.sent if self.sync is not None else int(time.monotonic() / 0.02)

    def wait_sample(self, what: str = "statusword") -> None:
        """Block until a TPDO1 answers a SYNC sent after this call; ``MotionError`` after
        ``ANSWER_CYCLES`` SYNCs without one."""
        t0, n0 = time.time(), self._cycles()
        hard_end = time.monotonic() + 30.0  # a SYNC producer that died
        pdo = self.tpdo[self.layout["sample"][0]]
        while self.sample_t <= t0:
            if self._cycles() - n0 > self.ANSWER_CYCLES or time.monotonic() > hard_end:
                raise MotionError(
                    f"axis {self.name} (node {self.id}): no {what} answering "
                    f"{self._cycles() - n0} SYNCs"
                )
            pdo.wait_for_reception(0.05)

    def enable(self) -> None:
        """Walk the state machine table to OPERATION ENABLED (resetting a fault on the way)."""
        n0 = self._cycles()
        while True:
            self.wait_sample()
            st = c.state_of(self.statusword)
            if st == "OPERATION ENABLED":
                return
            if self._cycles() - n0 > self.ENABLE_CYCLES:
                raise MotionError(
                    f"axis {self.name}: stuck in {st} on the way to OPERATION "
                    f"ENABLED (statusword 0x{self.statusword:04X}) after "
                    f"{self._cycles() - n0} SYNC cycles"
                )
            cw = c.TOWARDS_ENABLED.get(st)
            if cw == c.CW_FAULT_RESET:
                self.send_controlword(0)  # the reset is a rising edge of bit 7
                self.wait_sample()
            if cw is not None:
                self.send_controlword(cw)
            self.wait_sample()

    def set_mode(self, mode: str) -> None:
        """Switch the mode of operation (``"profile_position"``, ``"homing"``) and confirm it."""
        code = c.MODES[mode]
        with self._tx:
            if 0x6060 in self.rpdo_pointers:
                var, pdo = _mapped(self.rpdo_pointers, 0x6060)
                var.raw = code
                pdo.transmit()
            else:
                self.sdo[0x6060].raw = code
        n0 = self._cycles()
        hard_end = time.monotonic() + 30.0
        while self.mode_display != code:
            if self._cycles() - n0 > self.MODE_CYCLES or time.monotonic() > hard_end:
                raise MotionError(
                    f"axis {self.name}: mode {mode} ({code}) not confirmed, drive "
                    f"shows {self.mode_display}"
                )
            if 0x6061 in self.tpdo_pointers:
                _mapped(self.tpdo_pointers, 0x6061)[1].wait_for_reception(0.05)
            else:
                time.sleep(0.02)

    # --- non-blocking commands -------------------------------------------------------------
    def _setpoint(self, cw: int, target: int | None = None) -> None:
        """Controlword (and target) on the synchronous RPDO3: applied at the next SYNC."""
        m = self.rpdo[self.layout["setpoint"][0]]
        if target is not None:
            m[0x607A].raw = int(target)
        m[0x6040].raw = cw
        self._cw = cw
        m.transmit()

    def command_move(self, target_counts: int) -> None:
        with self._tx:
            if self.tripped:
                raise MotionError(f"axis {self.name}: quick-stopped, reset first")
            self._setpoint(
                c.CW_ENABLE_OPERATION | c.CW_NEW_SETPOINT | c.CW_CHANGE_IMMEDIATELY, target_counts
            )

    def release_setpoint(self) -> None:
        with self._tx:
            if not self.tripped:
                self._setpoint(c.CW_ENABLE_OPERATION | c.CW_CHANGE_IMMEDIATELY)

    def command_home(self) -> None:
        with self._tx:
            if self.tripped:
                raise MotionError(f"axis {self.name}: quick-stopped, reset first")
            self.send_controlword(c.CW_ENABLE_OPERATION | c.CW_HOMING_START)

    def quick_stop(self) -> None:
        """Quick stop at once (RPDO1), and on RPDO3 too, so that a set-point still waiting
        for its SYNC is replaced by the stop instead of starting the axis again."""
        with self._tx:
            self.tripped = True
            if 0x6040 not in self.rpdo_pointers:
                return  # not configured yet: nothing moves, and SDO would block
            try:
                self.send_controlword(c.CW_QUICK_STOP, stopping=True)
                self._setpoint(c.CW_QUICK_STOP)
            except Exception as e:  # a bus error must not hide the fault being handled
                log.error("axis %s: quick stop not sent: %s", self.name, e)

    def release(self) -> None:
        """The master leaves: the drive switched off (controlword shutdown: READY TO SWITCH
        ON, no torque held for nobody) and told to stop watching the master's heartbeat
        (0x1016:1 = 0), so that the master's silence after a clean stop is not taken for its
        death. A master killed never gets here: its drives fault, as they must."""
        with self._tx:
            if 0x6040 not in self.rpdo_pointers:
                return  # never configured: nothing enabled, nothing watched
            self.send_controlword(c.CW_SHUTDOWN, stopping=True)
        self._write(0x1016, 1, 0)

    def clear_trip(self) -> None:
        with self._tx:
            self.tripped = False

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
        if 0x6061 in self.tpdo_values:
            return int(self.tpdo_values[0x6061])
        return int(self.sdo[0x6061].raw)  # not PDO-mappable on this drive
