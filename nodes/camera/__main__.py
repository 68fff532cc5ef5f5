"""``python -m nodes.camera``: on each ``station_halted``, one ``camera_frame`` per camera,
then ``scan_event`` ``station_captured`` (the motion node's go-ahead).

Input ``halted`` (station_halted). Outputs ``frames`` (camera_frame), ``events``
(scan_event: station_captured, or fault after a capture failed ``retries + 1`` times).

A station's frames are published only when every camera delivered one, so a fault leaves
nothing of that station behind: the motion node holds the beam there and halts there
again after the reset. With the ``genicam`` backend a camera that stops answering is
reopened every ``reconnect_period`` s; once all answer, the node resets the motion node's
fault itself (param ``motion``: that node's name) and the scan resumes at the station; a
camera still gone after ``camera_timeout`` s ends the run (exit 1, ``watchdog.end_run``) naming
it. A station not captured is recorded in ``$REGOLAB_OUT/failures/camera.json``.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from nodes.camera.aravis import GigeSettings
from nodes.lib.debayer import RESOLUTIONS
from nodes.runtime import Node, Param

GIGE_DEFAULTS = GigeSettings()
PARAMS = {
    "backend": Param(str, "genicam", "folder | genicam | MODULE:CLASS (sim.camera:SimCamera)"),
    "model": Param(int, 3, "sim.camera: the terrain model"),
    "seed": Param(int, 1, "sim.camera: the scenario's seed"),
    "scale": Param(str, "small", "sim.camera: the scenario's scale"),
    "cache_dir": Param(str, "", "sim.camera: terrain cache folder"),
    "folder": Param(str, "", "folder backend: the <station>_<camera>.png images"),
    "calibration": Param(
        str, "", "nominal poses, sizes, serials; sim: the scenario's rig if empty"
    ),
    "cameras": Param(list, [], "genicam: the calibration's cameras to use (empty: all)"),
    "retries": Param(int, 2, "captures of a station tried again before its fault"),
    "inject_timeouts": Param(int, 0, "sim.camera only: the first n captures time out (tests)"),
    "send_bayer": Param(bool, True, "frames carry the raw Bayer image too"),
    "gray": Param(
        str,
        "half",
        "the frames' gray: half (2x2 mean, half the pixels) | full (edge-aware demosaic)",
        choices=RESOLUTIONS,
    ),
    # genicam (Aravis; harvesters when `producer`, a GenTL .cti file, is given); the defaults
    # are GigeSettings' (nodes/camera/aravis.py)
    "producer": Param(str, "", "genicam: a GenTL producer (.cti) for harvesters; empty: Aravis"),
    "serials": Param(dict, {}, "camera name -> serial, over the calibration's `serial`"),
    "trigger": Param(str, GIGE_DEFAULTS.trigger, "software | line0 | line1 ... (hardware trigger)"),
    "pixel_format": Param(
        str, GIGE_DEFAULTS.pixel_format, 'e.g. BayerRG8, Mono16; "" keeps the camera\'s'
    ),
    "exposure_us": Param(float, GIGE_DEFAULTS.exposure_us, "0 keeps the camera's", unit="us"),
    "gain": Param(float, GIGE_DEFAULTS.gain, "< 0 keeps the camera's"),
    "features": Param(dict, {}, "further GenICam features, set as given"),
    "packet_size": Param(
        int, GIGE_DEFAULTS.packet_size, "GigE packet size; 0 negotiates", unit="bytes"
    ),
    "packet_resend": Param(bool, GIGE_DEFAULTS.packet_resend, "GigE: ask for lost packets again"),
    "stream_buffers": Param(int, GIGE_DEFAULTS.stream_buffers, "frame buffers per camera stream"),
    "frame_timeout": Param(
        float, GIGE_DEFAULTS.frame_timeout_s, "from trigger to complete frame", unit="s"
    ),
    "start_timeout": Param(
        float, GIGE_DEFAULTS.start_timeout_s, "wait at start for cameras still booting", unit="s"
    ),
    "reconnect_period": Param(float, 1.0, "between attempts to reopen a lost camera", unit="s"),
    "camera_timeout": Param(
        float, 600.0, "a lost camera may stay away this long; 0 waits forever", unit="s"
    ),
    "motion": Param(str, "", "motion node whose camera fault this node resets"),
    "max_resumes": Param(int, 3, "auto-resumes per station after capture timeouts"),
}


def capture_station(backend, cameras, station: int, x_measured, retries: int, log):
    """Capture every camera; returns (frames, error). Timeouts are retried ``retries`` times."""
    from nodes.camera.backends import CameraTimeout

    out = []
    for cam in cameras:
        for attempt in range(retries + 1):
            try:
                out.append((cam, backend.capture(cam, station, x_measured), time.time_ns()))
                break
            except CameraTimeout as e:
                log.warning(
                    "station %d: %s (attempt %d of %d)", station, e, attempt + 1, retries + 1
                )
        else:
            return out, f"camera {cam} timed out {retries + 1} times at station {station}"
    return out, ""


def capture_triggered(backend, cameras, station: int, retries: int, log):
    """Trigger every camera together, again for those whose frame did not come (up to
    ``retries`` times); returns (frames in camera order, error, lost cameras)."""
    from nodes.camera.aravis import CameraLost

    shots, pending, errors = {}, list(cameras), {}
    for attempt in range(retries + 1):
        got, errors = backend.capture_all(pending, station)
        shots.update(got)
        pending = [c for c in pending if c in errors]
        for c in pending:
            log.warning(
                "station %d: %s (attempt %d of %d)", station, errors[c], attempt + 1, retries + 1
            )
        if not pending or all(isinstance(errors[c], CameraLost) for c in pending):
            break
    if pending:
        lost = [c for c in pending if isinstance(errors[c], CameraLost)]
        return [], (f"station {station}: " + "; ".join(str(errors[c]) for c in pending)), lost
    return [(c, shots[c], shots[c]["trigger_ns"]) for c in cameras], "", []


_EXTRA = (
    "serial",
    "pixel_format",
    "bayer_pattern",
    "trigger_ns",
    "device_frame_id",
    "device_stamp_ns",
)


class Recovery:
    """After a capture fault: the lost cameras, reopened until they answer, then the
    motion node's fault reset so that the scan halts at the station again."""

    def __init__(self, node, backend, p):
        self.node, self.backend, self.p, self.log = node, backend, p, node.log
        self.lost: dict[str, float] = {}  # camera -> monotonic time lost
        self.detail = ""  # the fault text sent to the motion node
        self.pending = False  # a reset of the motion node is due
        self.resumes: dict[int, int] = {}
        self.failed = False

    def fault(self, station: int, detail: str, lost: list[str]) -> None:
        now = time.monotonic()
        for c in lost:
            self.lost.setdefault(c, now)
        self.detail = detail
        n = self.resumes.get(station, 0)
        self.pending = bool(self.p["motion"]) and (bool(lost) or n < self.p["max_resumes"])
        if not lost:
            self.resumes[station] = n + 1

    def tick(self) -> None:
        for c in list(self.lost):
            if self.backend.reconnect(c):
                self.log.info("camera %s (serial %s) answers again", c, self.backend.serials[c])
                self.lost.pop(c)
            elif (
                self.p["camera_timeout"] > 0
                and time.monotonic() - self.lost[c] > self.p["camera_timeout"]
            ):
                self.log.error(
                    "camera %s (serial %s) not answering for %g s, giving up",
                    c,
                    self.backend.serials[c],
                    self.p["camera_timeout"],
                )
                self.failed = True
                self.node.stop()
                return
        if self.pending and not self.lost:
            self.reset_motion()

    def reset_motion(self) -> None:
        m = self.p["motion"]
        try:
            st = self.node.call(f"{m}/status", {}, timeout=5.0)
            if st.get("fault") and st["fault"] != self.detail:
                self.log.warning(
                    "%s holds another fault (%s): left to the operator", m, st["fault"]
                )
                self.pending = False
                return
            if not st.get("fault"):
                return  # the motion node has not taken the fault yet
            rep = self.node.call(f"{m}/fault_reset", {}, timeout=10.0)
            self.pending = False
            self.log.info(
                "cameras answer: %s reset, scan resumes at station %s", m, rep.get("station")
            )
        except Exception as e:  # service not there yet or refused: tried again next tick
            self.log.warning("cannot reset %s yet: %s", m, e)


def main(argv=None) -> int:
    from nodes.camera.backends import CameraError, make_backend
    from nodes.lib.calibration import CalibrationError, load_calibration
    from nodes.lib.debayer import gray8, gray_shape

    node = Node("camera", PARAMS, argv)
    p = node.params
    try:
        rig = load_calibration(p["calibration"]) if p["calibration"] else None
        backend = make_backend(p, rig, node.log)
    except (CameraError, CalibrationError) as e:
        node.log.error("%s", e)
        return 2
    if rig is None:
        rig = getattr(backend, "rig", None)
    if rig is None:
        node.log.error("backend %s has no rig of its own: give calibration", p["backend"])
        return 2
    cams = {c: rig.camera(c) for c in backend.cameras}
    frames_out = node.output("frames")
    events_out = node.output("events")
    triggered = hasattr(backend, "capture_all")
    rec = Recovery(node, backend, p)
    if triggered:
        node.timer("reconnect", p["reconnect_period"])
    node.ready()
    try:
        for ev in node.events():
            if ev.kind == "timer":
                if rec.lost or rec.pending:
                    rec.tick()
                continue
            if ev.kind != "input" or ev.msg.type != "station_halted":
                continue
            f = ev.msg.fields
            station, xm = int(f["station"]), [float(x) for x in f["x_measured"]]
            x_axis = float(np.mean(xm))
            lost = []
            try:
                if rec.lost:
                    rec.tick()
                if rec.lost:
                    shots, err = (
                        [],
                        "cameras not answering: "
                        + ", ".join(f"{c} (serial {backend.serials[c]})" for c in rec.lost),
                    )
                    lost = list(rec.lost)
                elif triggered:
                    shots, err, lost = capture_triggered(
                        backend, list(cams), station, p["retries"], node.log
                    )
                else:
                    shots, err = capture_station(
                        backend, list(cams), station, xm, p["retries"], node.log
                    )
            except CameraError as e:
                shots, err = [], str(e)
            if err:
                node.log.error("%s", err)
                record_failure(station, err, p["retries"] + 1)
                if triggered:
                    rec.fault(station, err, lost)
                events_out.send(
                    "scan_event",
                    {
                        "event": "fault",
                        "station": station,
                        "n_stations": int(f["n_stations"]),
                        "detail": err,
                    },
                )
                continue
            for cam, shot, stamp in shots:
                R, C = cams[cam].nominal_pose(x_axis)
                raw = shot["bayer"]
                # written straight into shared memory when the topic has it: sent without a copy
                gray = frames_out.loan(gray_shape(raw.shape, p["gray"]), np.uint8)
                bits = shot.get("bits", 8 * raw.itemsize)
                # a backend that names no pattern delivers RGGB (the simulation, files)
                pattern = shot.get("bayer_pattern", "RGGB")
                arrays = {
                    "gray": gray8(raw, p["gray"], bits, pattern, gray),
                    "R": R,
                    "C": C,
                }
                if p["send_bayer"]:
                    arrays["bayer"] = raw
                fields = {
                    "frame_id": f"{station}/{cam}",
                    "station": station,
                    "camera": cam,
                    "exposure_us": shot["exposure_us"],
                    "gain": shot["gain"],
                    "x_axis": x_axis,
                    "stamp_ns": stamp,
                    **{k: shot[k] for k in _EXTRA if k in shot},
                }
                frames_out.send("camera_frame", fields, arrays, frame_id=f"{station}/{cam}")
            events_out.send(
                "scan_event",
                {
                    "event": "station_captured",
                    "station": station,
                    "n_stations": int(f["n_stations"]),
                    "detail": f"{len(shots)} frames",
                },
            )
            node.log.info("station %d: %d frames", station, len(shots))
    finally:
        if hasattr(backend, "close"):
            backend.close()
    if rec.failed:
        from nodes.runtime.watchdog import end_run

        # the scan cannot go on without it: end the whole run, not just this node
        end_run(
            node.run_dir,
            node.name,
            "camera(s) not answering for more than "
            f"{p['camera_timeout']:g} s: "
            + ", ".join(f"{c} (serial {backend.serials[c]})" for c in rec.lost),
        )
        return 1
    return 0


def record_failure(station: int, err: str, attempts: int) -> None:
    """A station the cameras could not capture, in ``$REGOLAB_OUT/failures/camera.json`` for
    the report (the motion node holds the beam there: a fault)."""
    import os

    from nodes.lib.failures import FailureLog

    if os.environ.get("REGOLAB_OUT"):
        try:
            FailureLog(os.environ["REGOLAB_OUT"], "camera").add(
                "scan", f"station {station}", err, attempts
            )
        except OSError:
            pass  # the log line names the station already


if __name__ == "__main__":
    sys.exit(main())
