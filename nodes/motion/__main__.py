"""``python -m nodes.motion``: the beam's two CiA 402 axes over CANopen (see nodes/README.md).

Outputs: ``axis_state`` (latest, every other tick, both axes in one), ``station_halted``
(lossless), ``events`` (scan_event, motion_fault). Inputs: ``camera_events`` (scan_event
station_captured), ``estop`` (any message quick-stops both axes). Services ``<name>/home``,
``<name>/scan`` ({"stations": [...]} or {"plan": path}), ``<name>/stop``, ``<name>/estop``,
``<name>/fault_reset``, ``<name>/move_to`` ({"x": m}), ``<name>/status``.

Faults are seen by the beam's watchdog beside this loop (``nodes.motion.watchdog``), which
stops both axes at once and posts an event; the loop publishes the fault when it gets it.
"""

from __future__ import annotations

import logging
import sys
import time
from typing import TYPE_CHECKING

from nodes.lib.datasets import DRIVE_EDS
from nodes.runtime import Node, Param

if TYPE_CHECKING:
    from nodes.motion.scan import ScanSequencer

EDS_DEFAULT = str(DRIVE_EDS)

PARAMS = {
    "interface": Param(str, "remote", "python-can interface of the bus (remote: a can_remote hub)"),
    "channel": Param(str, None, "the bus's channel (remote: ws://HOST:PORT/)"),
    "axes": Param(list, ["a", "b"], "the beam's axis names"),
    "node_ids": Param(list, [1, 2], "CANopen node id of each axis's drive"),
    "eds": Param(str, EDS_DEFAULT, "the drives' EDS file"),
    "counts_per_metre": Param(float, 100000.0, "drive position counts per metre of travel"),
    "velocity": Param(float, 0.25, "profile velocity", unit="m/s"),
    "acceleration": Param(float, 0.5, "profile acceleration and deceleration", unit="m/s^2"),
    "homing_velocity": Param(float, 0.6, "search for the switch", unit="m/s"),
    "homing_method": Param(int, 17, "CiA 402 homing method"),
    "max_skew": Param(float, 0.002, "largest difference of the two axes' positions", unit="m"),
    "resume_skew_share": Param(
        float,
        0.5,
        "after a fault reset the scan moves on from a standing skew up to this share of "
        "max_skew, else it homes first (the rest is left to the move's own skew)",
    ),
    "following_error_window": Param(float, 0.02, "the drives' following error window", unit="m"),
    "heartbeat_ms": Param(int, 100, "the drives' heartbeat period", unit="ms"),
    "heartbeat_timeout": Param(float, 0.35, "a drive silent this long is lost", unit="s"),
    # the drives stop if this process dies or hangs
    "master_heartbeat_timeout": Param(
        float,
        0.5,
        "without the master's heartbeat this long each drive faults itself (0x1016)",
        unit="s",
    ),
    "sync_ms": Param(int, 20, "SYNC period (the drives' TPDOs follow it)", unit="ms"),
    "tick": Param(float, 0.02, "period of the node's control loop", unit="s"),
    "plan": Param(str, "", "plan.json: the stations of a scan"),
    "autostart": Param(bool, False, "scan the plan as soon as the node is ready"),
    "exit_when_done": Param(bool, False, "exit when the scan is done"),
    "capture_timeout": Param(
        float, 60.0, "a halted station not captured by then stops the beam", unit="s"
    ),
    "travel": Param(
        list,
        [],
        "[min, max] the beam may be commanded to; [] = [0, the plan's bin_length], widened to "
        "the plan's stations",
    ),
    # exit 1, so an unattended run ends naming the fault instead of holding the beam forever
    "fault_timeout": Param(
        float,
        600.0,
        "a fault may wait this long for an operator's fault_reset before the node gives up; "
        "0: wait",
        unit="s",
    ),
    "pass_id": Param(str, "scan", "pass_id of the scan's events"),
    "boot_timeout": Param(float, 10.0, "waiting for the drives", unit="s"),
}


def _settings(p):
    from nodes.motion.axis import AxisSettings

    cpm = p["counts_per_metre"]
    return AxisSettings(
        profile_velocity=int(p["velocity"] * cpm),
        profile_acceleration=int(p["acceleration"] * cpm),
        profile_deceleration=int(p["acceleration"] * cpm),
        quick_stop_deceleration=int(4 * p["acceleration"] * cpm),
        following_error_window=int(p["following_error_window"] * cpm),
        homing_method=p["homing_method"],
        homing_speed_switch=int(p["homing_velocity"] * cpm),
        homing_speed_zero=int(0.1 * p["homing_velocity"] * cpm),
        homing_acceleration=int(4 * p["acceleration"] * cpm),
        heartbeat_ms=p["heartbeat_ms"],
        tpdo_cycle_ms=p["sync_ms"],
        master_timeout_ms=int(round(p["master_heartbeat_timeout"] * 1000)),
    )


class MotionNode:
    def __init__(self, node: Node):
        from nodes.motion.beam import open_beam

        p = node.params
        self.node, self.p, self.log = node, p, node.log
        if len(p["axes"]) != len(p["node_ids"]):
            raise ValueError(
                f"params axes {p['axes']} and node_ids {p['node_ids']} differ in length"
            )
        self.network, self.beam = open_beam(
            p["interface"],
            p["channel"],
            [(str(a), int(i), p["eds"]) for a, i in zip(p["axes"], p["node_ids"], strict=True)],
            counts_per_metre=p["counts_per_metre"],
            settings=_settings(p),
            max_skew_m=p["max_skew"],
            resume_skew_share=p["resume_skew_share"],
            heartbeat_timeout_s=p["heartbeat_timeout"],
            limits_m=self._travel(p, node.log),
            on_fault=lambda: node.post("fault"),
        )
        self.state_out = node.output("axis_state")
        self.halted_out = node.output("station_halted")
        self.events_out = node.output("events")
        self.seq: ScanSequencer | None = None
        self.job: str | None = None  # None | "home" | "scan" | "move"
        self.halted_at = 0.0
        self.ticks = 0
        self.done_sent = False
        self.move_pending = False
        # (monotonic s, text) of the first fault since the last reset
        self.fault_since: tuple[float, str] | None = None
        self.failed = False

    @staticmethod
    def _travel(p, log) -> tuple[float, float] | None:
        if p["travel"]:
            if len(p["travel"]) != 2:
                raise ValueError(f"param travel must be [min, max] in metres, got {p['travel']}")
            return float(p["travel"][0]), float(p["travel"][1])
        if p["plan"]:
            from nodes.lib.scan_plan import load_plan

            plan = load_plan(p["plan"])
            length = getattr(plan, "bin_length", None)
            if length:
                # the plan's end stations may lie past the section (extra stations give its
                # ends as many views as its middle): the beam goes there by design
                stations = [float(x) for x in plan.stations] or [0.0]
                return min(0.0, min(stations)), max(float(length), max(stations))
        log.warning("no software limits: give travel = [min, max] or a plan with bin_length")
        return None

    # --- publishing ----------------------------------------------------------------------
    def event(self, kind: str, detail: str = "", station: int = -1) -> None:
        n = self.seq.n if self.seq else 0
        self.events_out.send(
            "scan_event",
            {"event": kind, "station": int(station), "n_stations": n, "detail": detail},
        )

    def on_fault(self, f) -> None:
        if self.seq:
            self.seq.pause()
        self.publish_fault(f)

    def publish_fault(self, f) -> None:
        if self.fault_since is None:
            self.fault_since = (
                time.monotonic(),
                f"{f.axis}: 0x{f.error_code:04X} {f.error_text} ({f.source})",
            )
        station = self.seq.next_index if self.seq else -1
        self.events_out.send(
            "motion_fault",
            {
                "axis": f.axis,
                "error_code": int(f.error_code),
                "error_text": f.error_text,
                "source": f.source,
                "station": int(station),
            },
        )
        self.event("fault", f"{f.axis}: 0x{f.error_code:04X} {f.error_text} ({f.source})", station)

    # --- scan flow -----------------------------------------------------------------------
    def _go(self, nxt) -> None:
        """Note the sequencer's decision; ``tick`` commands the move once the beam is free."""
        if nxt is not None:
            self.log.info("next: station %d at x = %.4f m", *nxt)
            self.move_pending = True
            return
        if self.seq is not None and self.seq.done and not self.done_sent:
            self.done_sent = True
            self.job = None
            self.event("done", f"{self.seq.n} stations", self.seq.n - 1)
            self.log.info("scan done: %d stations", self.seq.n)
            if self.p["exit_when_done"]:
                self.node.stop()

    def begin_scan(self, stations: list[float]) -> None:
        from nodes.motion.scan import ScanSequencer

        for x in stations:  # the whole scan is refused before the beam moves
            self.beam.check_target(float(x))
        self.seq = ScanSequencer(list(stations))
        self.done_sent = False
        self.job = "scan"
        self.event("started", f"{self.seq.n} stations", 0)
        self._go(self.seq.start())

    def tick(self) -> None:
        from nodes.motion.beam import Arrived, Fault, Homed

        for ev in self.beam.step():
            if isinstance(ev, Fault):
                self.on_fault(ev)
            elif isinstance(ev, Homed):
                self.log.info("homed at %s", ev.x_measured)
                if self.job == "home":
                    self.job = None
            elif isinstance(ev, Arrived):
                if self.job == "scan" and self.seq is not None and self.seq.phase == "moving":
                    i = self.seq.arrived()
                    self.halted_out.send(
                        "station_halted",
                        {
                            "station": i,
                            "n_stations": self.seq.n,
                            "x_plan": self.seq.stations[i],
                            "x_measured": [float(x) for x in ev.x_measured],
                            "pass_id": self.p["pass_id"],
                        },
                    )
                    self.halted_at = time.monotonic()
                elif self.job == "move":
                    self.job = None
        if self.job == "scan" and self.beam.fault is None and self.beam.phase == "idle":
            if not self.beam.homed:
                self.beam.start_home()
            elif self.move_pending and self.seq is not None and self.seq.phase == "moving":
                self.move_pending = False
                self.beam.start_move(self.seq.stations[self.seq.next_index])
        if (
            self.job == "scan"
            and self.seq is not None
            and self.seq.phase == "halted"
            and self.beam.fault is None
            and time.monotonic() - self.halted_at > self.p["capture_timeout"]
        ):
            self.seq.pause()
            self.seq.halted_sent.discard(self.seq.next_index)  # not captured: halt there again
            self.beam.stop(
                f"no station_captured for station {self.seq.next_index} within "
                f"{self.p['capture_timeout']} s",
                "capture_timeout",
                axis="camera",
            )
        timeout = self.p["fault_timeout"]
        if (
            self.fault_since is not None
            and timeout > 0
            and self.beam.fault is not None
            and time.monotonic() - self.fault_since[0] > timeout
            and not self.failed
        ):
            self.failed = True
            why = f"fault not reset within {timeout:g} s, giving up: {self.fault_since[1]}"
            self.log.error("%s", why)
            from nodes.runtime.watchdog import end_run

            end_run(self.node.run_dir, self.node.name, why)  # the run ends with us
            self.node.stop()
        self.ticks += 1
        if self.ticks % 2 == 0:
            self.state_out.send("axis_state", self.beam.axis_state())

    def on_camera_event(self, msg) -> None:
        if msg.type != "scan_event" or not self.seq:
            return
        if msg.fields.get("event") == "fault" and self.seq.phase == "halted":
            # the frames of this station are incomplete: halt here again after the reset
            self.seq.pause()
            self.seq.halted_sent.discard(self.seq.next_index)
            self.beam.stop(msg.fields.get("detail", "") or "camera fault", "camera", axis="camera")
            return
        if msg.fields.get("event") != "station_captured":
            return
        self.log.info("station %s captured (scan phase %s)", msg.fields["station"], self.seq.phase)
        self._go(self.seq.on_captured(int(msg.fields["station"])))

    # --- services ------------------------------------------------------------------------
    def srv_home(self, body):
        self.beam.start_home()
        self.job = "home"
        return {"ok": True}

    def srv_scan(self, body):
        stations = body.get("stations")
        if stations is None:
            stations = self._plan_stations(body.get("plan") or self.p["plan"])
        self.begin_scan(stations)
        return {"n_stations": len(stations)}

    def srv_stop(self, body):
        if self.seq:
            self.seq.pause()
        self.beam.stop(body.get("reason", "stop requested"))
        return {"ok": True}

    def srv_estop(self, body):
        """Emergency stop: both axes quick-stopped from any state; a reset is needed."""
        if self.seq:
            self.seq.pause()
        self.beam.stop(body.get("reason", "") or "emergency stop", "estop")
        return {"ok": True}

    def on_estop(self, msg) -> None:
        if self.seq:
            self.seq.pause()
        self.beam.stop(str(msg.fields.get("reason", "") or f"emergency stop ({msg.type})"), "estop")

    def srv_fault_reset(self, body):
        # published before they are reset; one latched after this take interrupts the reset
        # (between the take and a later count it would be neither published nor interrupting)
        pending, since = self.beam.watch.take_counted()
        for f in pending:
            self.on_fault(f)
        self.beam.fault_reset(since)
        self.fault_since = None
        self.event("reset", "", self.seq.next_index if self.seq else -1)
        if self.job == "scan" and self.seq and not self.seq.done:
            self.event("resumed", f"at station {self.seq.next_index}", self.seq.next_index)
            self._go(self.seq.start())
        return {"homed": self.beam.homed, "station": self.seq.next_index if self.seq else -1}

    def srv_move_to(self, body):
        if "x" not in body:
            raise ValueError("move_to needs {'x': metres}")
        self.beam.start_move(float(body["x"]))
        self.job = "move"
        return {"ok": True}

    def srv_status(self, body):
        return {
            "phase": self.beam.phase,
            "homed": self.beam.homed,
            "job": self.job or "",
            "station": self.seq.next_index if self.seq else -1,
            "captured": list(self.seq.captured) if self.seq else [],
            "fault": self.beam.fault.error_text if self.beam.fault else "",
            "positions": self.beam.positions_m(),
            "max_skew": self.beam.max_skew_seen_m,
            # how late this process ran: SYNC slots lost and heartbeats sent late
            "sync_late": self.beam.sync.late if self.beam.sync else 0,
            "heartbeats_late": self.beam.heartbeat.late if self.beam.heartbeat else 0,
        }

    @staticmethod
    def _plan_stations(path: str) -> list[float]:
        if not path:
            raise ValueError(
                "no plan: give {'stations': [...]} or {'plan': path} or the plan param"
            )
        from nodes.lib.scan_plan import load_plan

        return list(load_plan(path).stations)


def main(argv=None) -> int:
    node = Node("motion", PARAMS, argv)
    logging.getLogger("canopen").setLevel(logging.WARNING)
    from nodes.motion.axis import MotionError

    try:
        m = MotionNode(node)
    except MotionError as e:
        node.log.error("drives not usable: %s", e)
        return 1
    end = time.monotonic() + node.params["boot_timeout"]
    while True:  # the drives may still be starting
        try:
            m.beam.boot()
            break
        except MotionError as e:
            if "EDS lacks" in str(e) or "not PDO-mappable" in str(e) or "drive modes" in str(e):
                node.log.error("drives not usable: %s", e)  # no waiting will change this
                m.network.disconnect()
                return 1
            if time.monotonic() > end:
                node.log.error("drives not ready: %s", e)
                m.network.disconnect()
                return 1
            time.sleep(0.5)
        except Exception as e:
            if time.monotonic() > end:
                node.log.error("drives not ready: %s", e)
                m.network.disconnect()
                return 1
            time.sleep(0.5)
    for name in ("home", "scan", "stop", "estop", "fault_reset", "move_to", "status"):
        node.service(f"{node.name}/{name}", getattr(m, f"srv_{name}"))
    node.timer("tick", node.params["tick"])
    node.ready()
    if node.params["autostart"]:
        m.begin_scan(m._plan_stations(node.params["plan"]))
    try:
        for ev in node.events():
            try:
                if ev.kind in ("timer", "post"):
                    m.tick()
                elif ev.kind == "input" and ev.port == "estop":
                    m.on_estop(ev.msg)
                elif ev.kind == "input":
                    m.on_camera_event(ev.msg)
            except Exception as e:  # a refused command is logged; the node goes on
                node.log.error("%s: %s: %s", ev.port, type(e).__name__, e)
    finally:
        for ax in m.beam.axes:
            ax.quick_stop() if m.beam.phase in ("homing", "ack", "moving") else None
        try:
            m.beam.watch.close()
            for ax in m.beam.axes:
                try:
                    ax.release()
                except Exception as e:  # a drive gone already: nothing to release
                    node.log.warning("axis %s not released: %s", ax.name, e)
            m.beam.sync.stop()
            if m.beam.heartbeat is not None:
                m.beam.heartbeat.close()
            m.network.disconnect()
        except Exception as e:  # the hub may be gone first at the end of a run
            node.log.debug("CAN disconnect: %s", e)
    return 1 if m.failed else 0


if __name__ == "__main__":
    sys.exit(main())
