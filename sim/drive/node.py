"""A simulated CiA 402 drive on a CAN bus: a canopen ``LocalNode`` around ``DriveModel``.

The object dictionary comes from an EDS (ours, ``regolab_drive.eds``, or a vendor's); the
drive answers SDO and NMT, produces heartbeats (CiA 301 0x1017) and EMCY, applies RPDOs
(asynchronous at once, synchronous at the next SYNC), sends TPDOs on their event timer, on
change (type 254/255, inhibit time respected) or every n-th SYNC (type 1-240), and reloads
its PDO configuration when the master rewrites it over SDO.

Timing is the hardware's, not this process's (``sim.drive.clock``): the axis moves as a
function of the bus clock, a command takes effect at the time its frame was on the bus, a
synchronous TPDO samples the axis at its SYNC's instant and carries that instant as its
timestamp, and heartbeats leave on an absolute schedule. When the process gets the CPU too
late to keep that schedule it says so (``late`` counters in ``status()``, a warning per late
heartbeat): a loaded machine then shows the simulator's lateness instead of hiding it.

Fault injection, over SDO so that any CAN client (a test, a service) can use it: write the
UNSIGNED8 object 0x2F00 (added to whatever EDS is loaded) with 1 over-current (EMCY
0x2310), 2 following error (the motor stalls until the drive faults), 3 stop answering
(no heartbeat, PDO or SDO any more), 4 answer again, 5 the axis pushed by ``BUMP_COUNTS``
where it stands (no fault: the drive holds the new position).
"""

from __future__ import annotations

import functools
import json
import logging
import os
import struct
import threading
import time
from pathlib import Path

import canopen
from canopen import objectdictionary as odm

from nodes.lib.canbus import stamped
from nodes.lib.heartbeat import HeartbeatProducer
from nodes.runtime.atomic import write_text
from sim.drive.clock import Timeline
from sim.drive.model import DriveModel, Params

log = logging.getLogger("sim.drive")

INJECT_INDEX = 0x2F00
INJECT = {1: "over_current", 2: "following_error", 3: "silent", 4: "answer", 5: "bump"}
BUMP_COUNTS = 150  # the axis pushed by a "bump": 1.5 mm at the motion node's 100000 counts/m
_LIVE = (0x6041, 0x6064, 0x606C, 0x6061, 0x6062, 0x60F4, 0x603F, 0x1001)
_PARAMS = {  # Params field: (index, subindex)
    "profile_velocity": (0x6081, 0),
    "profile_acceleration": (0x6083, 0),
    "profile_deceleration": (0x6084, 0),
    "quick_stop_deceleration": (0x6085, 0),
    "quick_stop_option": (0x605A, 0),
    "limit_min": (0x607D, 1),
    "limit_max": (0x607D, 2),
    "following_error_window": (0x6065, 0),
    "following_error_timeout_ms": (0x6066, 0),
    "position_window": (0x6067, 0),
    "homing_method": (0x6098, 0),
    "homing_speed_switch": (0x6099, 1),
    "homing_speed_zero": (0x6099, 2),
    "homing_acceleration": (0x609A, 0),
    "home_offset": (0x607C, 0),
}


def load_od(eds: str | os.PathLike, node_id: int) -> odm.ObjectDictionary:
    """The EDS as an object dictionary for ``node_id``, plus the sim's injection object."""
    if not Path(eds).is_file():
        raise FileNotFoundError(f"drive EDS not found: {eds}")
    od = canopen.import_od(str(eds), node_id=node_id)
    for idx in (0x6040, 0x6041, 0x6060, 0x6061, 0x6064, 0x607A, 0x1017):
        if idx not in od:
            raise ValueError(f"{eds}: not a CiA 402 position drive (object 0x{idx:04X} missing)")
    var = odm.ODVariable("Sim fault injection", INJECT_INDEX)
    var.data_type = odm.UNSIGNED8
    var.access_type = "rw"
    var.default = 0
    od.add_object(var)
    return od


class SimDrive:
    """One drive process's CAN side. ``run()`` ticks until ``stop()``."""

    def __init__(
        self,
        bus,
        node_id: int,
        eds: str | os.PathLike,
        *,
        phys_counts: float = 0.0,
        heartbeat_ms: int | None = 100,
        tick_s: float = 0.005,
        state_file: str | os.PathLike | None = None,
    ):
        if not 1 <= node_id <= 127:
            raise ValueError(f"node_id must be 1..127, got {node_id}")
        self.node_id = node_id
        self.tick_s = float(tick_s)
        self.state_file = Path(state_file) if state_file else None
        if self.state_file and self.state_file.is_file():
            # the axis did not move while its drive was off: start where it stood
            phys_counts = float(json.loads(self.state_file.read_text())["phys_counts"])
        self.od = load_od(eds, node_id)
        self.bus = bus
        self.network = canopen.Network(bus)
        self.node = canopen.LocalNode(node_id, self.od)
        self.network.add_node(self.node)
        modes = self._od_default(0x6502, 0) if 0x6502 in self.od else None
        self.params = Params()
        self._params_dirty = True
        self._pdo_dirty = True
        self._lock = threading.RLock()
        self.clock = Timeline(
            DriveModel(phys=phys_counts, supported_modes=int(modes or 0x21)),
            self._param_now,
            time.time(),
        )
        self._stop = threading.Event()
        self._silent = False
        self._sync_count = 0
        self._pending_sync_rpdo: list = []
        self._tx_last: dict[int, tuple[float, bytes]] = {}
        self._nmt_reset: int | None = None
        self._last_state_write = 0.0
        self._sample: DriveModel | None = None  # the model a TPDO being sent describes
        self._emcy_sent = 0
        # consumer heartbeat (0x1016:1): the master's node id and time; a drive that stops
        # hearing its master faults itself (EMCY 0x8130), as a drive does when the master or
        # its own bus connection dies
        self._consumer: tuple[int, float] | None = None
        self._master_hb_t: float | None = None
        self._consumer_tripped = False
        if heartbeat_ms is not None:
            self.node.data_store.setdefault(0x1017, {})[0] = struct.pack("<H", int(heartbeat_ms))
        nmt = self.node.nmt
        self.heartbeat = HeartbeatProducer(
            self.network.send_message, lambda: nmt._state, 0, node_id
        )
        # canopen's producer is a python-can periodic task: no schedule of its own, bursts after
        # a stall, lateness unseen. Ours replaces it behind the same NmtSlave calls.
        nmt.start_heartbeat = self._start_heartbeat  # type: ignore[method-assign]
        nmt.stop_heartbeat = self.heartbeat.stop  # type: ignore[method-assign]
        nmt.update_heartbeat = lambda: None  # type: ignore[method-assign]
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        for m in self.node.rpdo.values():
            m.add_callback(self._on_rpdo)
        self.network.subscribe(0x80, self._on_sync)
        self.network.subscribe(0, self._on_nmt)

    @property
    def model(self) -> DriveModel:
        return self.clock.model

    def _start_heartbeat(self, heartbeat_time_ms: int) -> None:
        self.node.nmt._heartbeat_time_ms = heartbeat_time_ms
        self.heartbeat.set_period(heartbeat_time_ms)

    def status(self) -> dict:
        """How far this process fell behind the hardware it stands for."""
        hb = self.heartbeat
        return {
            "heartbeats": hb.sent,
            "heartbeats_late": hb.late,
            "heartbeat_max_late_ms": round(hb.max_late_s * 1000, 1),
            "inputs_beyond_horizon": self.clock.late_inputs,
            "max_input_lag_ms": round(self.clock.max_input_lag_s * 1000, 1),
            "state": self.model.state,
            "position": self.model.position_actual,
        }

    # --- object dictionary -------------------------------------------------------------
    def _var(self, index: int, sub: int = 0) -> odm.ODVariable:
        obj = self.od[index]
        return obj if isinstance(obj, odm.ODVariable) else obj[sub]

    def _od_default(self, index, sub):
        obj = self._var(index, sub)
        return obj.value if obj.value is not None else obj.default

    def _value(self, index: int, sub: int = 0):
        obj = self._var(index, sub)
        raw = self.node.data_store.get(index, {}).get(sub)
        if raw is None:
            # some vendors' files give an object neither a value nor a default: 0 at power-on
            return (
                obj.value
                if obj.value is not None
                else (obj.default if obj.default is not None else 0)
            )
        return obj.decode_raw(raw)

    def _on_read(self, index, subindex, od):
        if index not in _LIVE:
            return None
        with self._lock:
            m = self._sample
            if m is None:
                self.clock.advance(time.time())
                m = self.model
            return {
                0x6041: m.statusword,
                0x6064: m.position_actual,
                0x606C: m.velocity_actual,
                0x6061: m.mode,
                0x6062: int(round(m.demand)),
                0x60F4: m.following_error,
                0x603F: m.error_code,
                0x1001: 0x01 if m.error_code else 0,
            }[index]

    def _on_write(self, index, subindex, od, data):
        value = od.decode_raw(data)
        with self._lock:
            # canopen stores the value only after its write callbacks: store it now, or a
            # reload between the two (PDO layout, parameters) reads the old value and is
            # never asked again
            self.node.data_store.setdefault(index, {})[subindex] = bytes(data)
            now = time.time()
            if index == 0x6040:
                self._command(now, int(value), float(self._value(0x607A)))
            elif index == 0x6060:
                self.clock.apply(now, lambda m, v=int(value): m.set_mode(v))
            elif index == INJECT_INDEX:
                self._inject(int(value))
            elif 0x1400 <= index <= 0x1BFF:
                self._pdo_dirty = True
                if subindex == 1 and (index <= 0x15FF or 0x1800 <= index <= 0x19FF):
                    # a COB-ID written last enables the PDO as configured: from the next
                    # frame on, as on a drive, not when this process's tick comes round
                    self._reload_pdos()
            elif index == 0x1016 and subindex == 1:
                self._set_consumer(int(value))
            else:
                self._params_dirty = True

    def _set_consumer(self, value: int) -> None:
        node_id, ms = (value >> 16) & 0x7F, value & 0xFFFF
        if self._consumer:
            self.network.unsubscribe(0x700 + self._consumer[0], self._on_master_heartbeat)
        self._consumer = (node_id, ms / 1000.0) if node_id and ms else None
        self._master_hb_t = None  # monitoring starts with the first heartbeat
        self._consumer_tripped = False
        if self._consumer:
            self.network.subscribe(0x700 + node_id, self._on_master_heartbeat)

    def _on_master_heartbeat(self, can_id, data, timestamp) -> None:
        if self._silent:
            return
        self._master_hb_t = timestamp or time.time()
        self._consumer_tripped = False

    def _check_consumer(self, now: float) -> None:
        if self._consumer is None or self._master_hb_t is None or self._consumer_tripped:
            return
        deadline = self._master_hb_t + self._consumer[1]
        if now > deadline:
            self._consumer_tripped = True
            log.warning(
                "node %d: no heartbeat from the master (node %d) for %.2f s: fault",
                self.node_id,
                self._consumer[0],
                now - self._master_hb_t,
            )
            self.clock.apply(deadline, lambda m: m.fault(0x8130))

    def _command(self, t: float, cw: int, target: float) -> None:
        p = self._param_now()
        self.clock.apply(t, lambda m: m.controlword(cw, target, p))

    def _param_now(self) -> Params:
        if self._params_dirty:
            vals = {}
            for name, (i, s) in _PARAMS.items():
                if i in self.od:
                    v = self._value(i, s)
                    if v is not None:
                        vals[name] = v
            self.params = Params(**vals)
            self._params_dirty = False
        return self.params

    def inject(self, kind: str) -> dict:
        """Fault injection by name (the node's ``<name>/inject`` service): over_current,
        following_error, silent, answer, bump."""
        codes = {v: k for k, v in INJECT.items()}
        if kind not in codes:
            raise ValueError(f"unknown fault {kind!r}; one of {sorted(codes)}")
        with self._lock:
            self._inject(codes[kind])
        return {"injected": kind}

    def _inject(self, code: int) -> None:
        kind = INJECT.get(code)
        log.warning("node %d: fault injection %s", self.node_id, kind)
        now = time.time()
        if kind == "over_current":
            self.clock.apply(now, lambda m: m.fault(0x2310))
        elif kind == "following_error":
            self.clock.apply(now, lambda m: setattr(m, "stalled", True))
        elif kind == "bump":
            self.clock.apply(now, lambda m: m.bump(BUMP_COUNTS))
        elif kind == "silent":
            self._silent = True
            self.heartbeat.stop()
        elif kind == "answer" and self._silent:
            self._silent = False
            self.heartbeat.set_period(self.node.nmt._heartbeat_time_ms)

    # --- PDO and NMT -------------------------------------------------------------------
    def _on_rpdo(self, pdo_map) -> None:
        if self._silent or self.node.nmt.state != "OPERATIONAL":
            return
        if pdo_map.trans_type is not None and pdo_map.trans_type <= 240:
            with self._lock:
                self._pending_sync_rpdo.append((pdo_map, bytes(pdo_map.data)))
            return
        self._apply_rpdo(pdo_map, bytes(pdo_map.data), pdo_map.timestamp or time.time())

    def _apply_rpdo(self, pdo_map, data: bytes, t: float) -> None:
        """The RPDO's objects as of bus time ``t``: stored first, so that a controlword sees
        its target position, then the commands applied at ``t``."""
        with self._lock:
            saved = pdo_map.data
            pdo_map.data = bytearray(data)
            values = [(v.index, v.subindex, v.od, v.get_data()) for v in pdo_map.map if v.length]
            pdo_map.data = saved
            cw = None
            for index, sub, od, raw in values:
                self.node.data_store.setdefault(index, {})[sub] = bytes(raw)
                if index == 0x6040:
                    cw = raw
                elif index == 0x6060:
                    mode = int(od.decode_raw(raw))
                    self.clock.apply(t, functools.partial(DriveModel.set_mode, mode=mode))
                else:
                    self._params_dirty = True
            if cw is not None:
                self._command(t, int(self._var(0x6040).decode_raw(cw)), float(self._value(0x607A)))

    def _on_sync(self, can_id, data, timestamp) -> None:
        if self._silent or self.node.nmt.state != "OPERATIONAL":
            return
        t = timestamp or time.time()
        with self._lock:
            pending, self._pending_sync_rpdo = self._pending_sync_rpdo, []
        for pdo_map, payload in pending:
            self._apply_rpdo(pdo_map, payload, t)
        self._sync_count += 1
        with self._lock:
            due = [
                m
                for m in self.node.tpdo.values()
                if m.enabled
                and m.trans_type is not None
                and 1 <= m.trans_type <= 240
                and self._sync_count % m.trans_type == 0
            ]
            if not due:
                return
            # sampled at the SYNC's instant and stamped with it, however late we got here
            self._sample = self.clock.at(t)
            try:
                with stamped(self.bus, t):
                    for m in due:
                        self._transmit(m)
            finally:
                self._sample = None

    def _on_nmt(self, can_id, data, timestamp) -> None:
        cmd, node_id = struct.unpack_from("BB", data)
        if node_id in (0, self.node_id) and cmd in (0x81, 0x82):
            self._nmt_reset = cmd

    def _reload_pdos(self) -> None:
        for maps in (self.node.tpdo, self.node.rpdo):
            for m in maps.values():
                try:
                    m.read()
                except (canopen.SdoAbortedError, KeyError) as e:
                    log.warning(
                        "node %d: PDO %s unreadable: %s", self.node_id, m.com_record.od.name, e
                    )
                    m.enabled = False
        self._pdo_dirty = False

    def _transmit(self, m) -> None:
        for v in m.map:
            if v.length:
                v.set_data(self.node.get_data(v.index, v.subindex))
        m.transmit()

    def _tpdos_due(self, now: float) -> None:
        for n, m in self.node.tpdo.items():
            if not m.enabled or m.trans_type not in (254, 255):
                continue
            for v in m.map:
                if v.length:
                    v.set_data(self.node.get_data(v.index, v.subindex))
            data = bytes(m.data)
            last_t, last_data = self._tx_last.get(n, (-1e9, b""))
            timer = (m.event_timer or 0) / 1000.0
            inhibit = (m.inhibit_time or 0) / 10000.0
            due = (timer > 0 and now - last_t >= timer) or (
                data != last_data and now - last_t >= inhibit
            )
            if due:
                m.transmit()
                self._tx_last[n] = (now, data)

    def boot(self) -> None:
        """Boot-up message, PRE-OPERATIONAL, heartbeat producer started (CiA 301)."""
        # PRE-OPERATIONAL before the boot-up frame leaves: a master answering the boot-up
        # at once (NMT start) must not be overwritten by our own transition afterwards
        nmt = self.node.nmt
        self.heartbeat.stop()
        nmt._state = 127
        self.network.send_message(0x700 + self.node_id, b"\x00")
        self._start_heartbeat(int(self._var(0x1017).decode_raw(self.node.get_data(0x1017, 0))))

    def _reset(self, cmd: int) -> None:
        for idx in list(self.node.data_store):
            if cmd == 0x81 or 0x1000 <= idx <= 0x1FFF:
                del self.node.data_store[idx]
        self._params_dirty = self._pdo_dirty = True
        self._tx_last.clear()
        self._set_consumer(0)
        self.boot()

    # --- time --------------------------------------------------------------------------
    def step(self) -> None:
        now = time.time()
        with self._lock:
            if self._nmt_reset is not None:
                cmd, self._nmt_reset = self._nmt_reset, None
                self._reset(cmd)
            if self._pdo_dirty:
                self._reload_pdos()
            self.clock.advance(now)
            self._check_consumer(now)
            log_ = self.model.emcy_log
            emcy, self._emcy_sent = log_[self._emcy_sent :], len(log_)
        sdo_on = self.node.sdo.on_request in self.network.subscribers.get(
            self.node.sdo.rx_cobid, []
        )
        if self._silent:
            if sdo_on:
                self.network.unsubscribe(self.node.sdo.rx_cobid, self.node.sdo.on_request)
            return
        if not sdo_on:
            self.network.subscribe(self.node.sdo.rx_cobid, self.node.sdo.on_request)
        for code in emcy:
            if code:
                self.node.emcy.send(code, 0x01)
            else:
                self.node.emcy.reset()
        if self.node.nmt.state == "OPERATIONAL":
            self._tpdos_due(time.monotonic())
        mono = time.monotonic()
        if self.state_file and mono - self._last_state_write > 0.2:
            write_text(self.state_file, json.dumps({"phys_counts": self.model.actual_phys}))
            self._last_state_write = mono

    def run(self) -> None:
        self.network.connect()
        self.boot()
        while not self._stop.is_set():
            self._stop.wait(self.tick_s)
            self.step()

    def stop(self) -> None:
        self._stop.set()

    def close(self) -> None:
        try:
            self.heartbeat.close()
            self.network.disconnect()
        except Exception as e:  # the hub may be gone first at the end of a run
            log.debug("CAN disconnect: %s", e)
