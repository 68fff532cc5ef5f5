"""``python -m nodes.camera``: on each ``station_halted``, one ``camera_frame`` per camera,
then ``scan_event`` ``station_captured`` (the motion node's go-ahead).

Input ``halted`` (station_halted). Outputs ``frames`` (camera_frame), ``events``
(scan_event: station_captured, or fault after a capture failed ``retries + 1`` times).
"""
from __future__ import annotations

import sys
import time

import numpy as np

from nodes.runtime import Node

PARAMS = {
    "backend": (str, "sim"),          # sim | folder | genicam
    "model": (int, 3), "seed": (int, 1), "scale": (str, "small"), "cache_dir": (str, ""),
    "folder": (str, ""),
    "producer": (str, ""), "cameras": (list, []),
    "calibration": (str, ""),         # for the nominal poses; sim: the scenario's rig if empty
    "retries": (int, 2),
    "inject_timeouts": (int, 0),      # sim only: the first n captures time out (tests)
    "send_bayer": (bool, True),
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
                log.warning("station %d: %s (attempt %d of %d)", station, e, attempt + 1, retries + 1)
        else:
            return out, f"camera {cam} timed out {retries + 1} times at station {station}"
    return out, ""


def main(argv=None) -> int:
    from nodes.calibration import load_calibration
    from nodes.camera.backends import CameraError, make_backend
    from nodes.camera.debayer import bayer_to_gray_half
    node = Node("camera", PARAMS, argv)
    p = node.params
    try:
        backend = make_backend(p)
    except CameraError as e:
        node.log.error("%s", e)
        return 2
    if p["calibration"]:
        rig = load_calibration(p["calibration"])
    elif p["backend"] == "sim":
        rig = backend.scenario.rig
    else:
        node.log.error("param 'calibration' is required for the %s backend", p["backend"])
        return 2
    cams = {c: rig.camera(c) for c in backend.cameras}
    frames_out = node.output("frames")
    events_out = node.output("events")
    node.ready()
    for ev in node.events():
        if ev.kind != "input" or ev.msg.type != "station_halted":
            continue
        f = ev.msg.fields
        station, xm = int(f["station"]), [float(x) for x in f["x_measured"]]
        x_axis = float(np.mean(xm))
        try:
            shots, err = capture_station(backend, list(cams), station, xm, p["retries"], node.log)
        except CameraError as e:
            shots, err = [], str(e)
        if err:
            node.log.error("%s", err)
            events_out.send("scan_event", {"event": "fault", "station": station,
                                           "n_stations": int(f["n_stations"]), "detail": err})
            continue
        for cam, shot, stamp in shots:
            R, C = cams[cam].nominal_pose(x_axis)
            bayer = shot["bayer"]
            # written straight into shared memory when the topic has it: sent without a copy
            gray = frames_out.loan((bayer.shape[0] // 2, bayer.shape[1] // 2), bayer.dtype)
            arrays = {"gray": bayer_to_gray_half(bayer, out=gray), "R": R, "C": C}
            if p["send_bayer"]:
                arrays["bayer"] = bayer
            frames_out.send("camera_frame", {
                "frame_id": f"{station}/{cam}", "station": station, "camera": cam,
                "exposure_us": shot["exposure_us"], "gain": shot["gain"], "x_axis": x_axis,
                "stamp_ns": stamp}, arrays, frame_id=f"{station}/{cam}")
        events_out.send("scan_event", {"event": "station_captured", "station": station,
                                       "n_stations": int(f["n_stations"]),
                                       "detail": f"{len(shots)} frames"})
        node.log.info("station %d: %d frames", station, len(shots))
    return 0


if __name__ == "__main__":
    sys.exit(main())
