"""Camera backends: where the frames of a station come from.

Each backend has ``cameras`` (names, in rig order) and ``capture(camera, station,
x_measured) -> dict(bayer=(H, W) RGGB uint8/uint16, exposure_us, gain)``; a capture that
does not complete raises ``CameraTimeout`` (retried by the node), anything else
``CameraError``.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np


class CameraError(RuntimeError):
    """A camera backend cannot start or a capture failed; the message says which and why."""


class CameraTimeout(CameraError):
    """A capture did not complete in time (may succeed when retried)."""


class SimBackend:
    """Renders through ``sim.scenario.Scenario``: the TRUE pose of the station, i.e. with
    the beam's perturbation and the measured axis positions, as the real rig would see."""

    def __init__(self, model: int, seed: int, scale: str, cache_dir: str = "",
                 inject_timeouts: int = 0):
        from sim.scenario import Scenario
        self.scenario = Scenario(model=model, seed=seed, scale=scale, cache_dir=cache_dir or None)
        self.cameras = list(self.scenario.rig.names)
        self._timeouts_left = int(inject_timeouts)   # test hook: the first n captures time out

    def capture(self, camera: str, station: int, x_measured) -> dict:
        if self._timeouts_left > 0:
            self._timeouts_left -= 1
            raise CameraTimeout(f"{camera}: simulated capture timeout")
        f = self.scenario.render(camera, station, x_measured)
        return {"bayer": f["bayer"], "exposure_us": float(f["exposure_us"]), "gain": float(f["gain"])}


_NAME = re.compile(r"^(\d+)_(.+)\.(png|pgm|tif|tiff)$", re.IGNORECASE)


class FolderBackend:
    """A recorded image set replayed as cameras: ``<folder>/<station>_<camera>.png`` raw
    Bayer mosaics (8 or 16 bit, read with OpenCV), optional ``meta.json``
    ``{"<station>/<camera>": {"exposure_us": .., "gain": ..}}``."""

    def __init__(self, folder: str):
        d = Path(folder)
        if not d.is_dir():
            raise CameraError(f"folder backend: image folder not found: {d}")
        self.files: dict[tuple[int, str], Path] = {}
        for p in sorted(d.iterdir()):
            m = _NAME.match(p.name)
            if m:
                self.files[(int(m.group(1)), m.group(2))] = p
        if not self.files:
            raise CameraError(f"folder backend: no <station>_<camera>.png images in {d}")
        self.cameras = sorted({cam for _, cam in self.files})
        meta = d / "meta.json"
        self.meta = json.loads(meta.read_text()) if meta.is_file() else {}

    def capture(self, camera: str, station: int, x_measured) -> dict:
        import cv2
        p = self.files.get((station, camera))
        if p is None:
            raise CameraError(f"folder backend: no image for station {station} camera {camera}")
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if img is None or img.ndim != 2:
            raise CameraError(f"folder backend: {p} is not a single-channel Bayer image")
        m = self.meta.get(f"{station}/{camera}", {})
        return {"bayer": img, "exposure_us": float(m.get("exposure_us", 0.0)),
                "gain": float(m.get("gain", 1.0))}


class GenicamBackend:
    """GigE Vision / USB3 Vision cameras through harvesters and a GenTL producer (.cti)."""

    def __init__(self, producer: str, cameras: list[str], timeout_s: float = 2.0):
        if not producer:
            raise CameraError("genicam backend: no GenTL producer given (param 'producer', the "
                              "path of a .cti file from the camera vendor's SDK)")
        if not Path(producer).is_file():
            raise CameraError(f"genicam backend: GenTL producer file not found: {producer}")
        try:
            from harvesters.core import Harvester
        except ImportError:
            raise CameraError("genicam backend: the 'harvesters' package is not installed "
                              "(pip install harvesters)") from None
        self.h = Harvester()
        self.h.add_file(producer)
        self.h.update()
        if len(self.h.device_info_list) < len(cameras):
            raise CameraError(f"genicam backend: {len(self.h.device_info_list)} camera(s) found "
                              f"through {producer}, {len(cameras)} expected")
        self.cameras = list(cameras)
        self.timeout_s = timeout_s
        self.ia = {name: self.h.create(i) for i, name in enumerate(cameras)}
        for ia in self.ia.values():
            ia.start()

    def capture(self, camera: str, station: int, x_measured) -> dict:
        from genicam.gentl import TimeoutException
        ia = self.ia[camera]
        try:
            with ia.fetch(timeout=self.timeout_s) as buf:
                c = buf.payload.components[0]
                img = np.array(c.data, copy=True).reshape(c.height, c.width)
        except TimeoutException:
            raise CameraTimeout(f"{camera}: no image within {self.timeout_s} s") from None
        nm = ia.remote_device.node_map
        return {"bayer": img, "exposure_us": float(nm.ExposureTime.value), "gain": float(nm.Gain.value)}


def make_backend(params: dict):
    kind = params["backend"]
    if kind == "sim":
        return SimBackend(params["model"], params["seed"], params["scale"], params["cache_dir"],
                          params["inject_timeouts"])
    if kind == "folder":
        return FolderBackend(params["folder"])
    if kind == "genicam":
        return GenicamBackend(params["producer"], params["cameras"])
    raise CameraError(f"unknown camera backend {kind!r} (sim | folder | genicam)")
