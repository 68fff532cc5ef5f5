"""Camera backends: where the frames of a station come from.

Each backend has ``cameras`` (names, in rig order) and ``capture(camera, station,
x_measured) -> dict(bayer=(H, W) raw uint8/uint16, exposure_us, gain)``; a capture that
does not complete raises ``CameraTimeout`` (retried by the node), anything else
``CameraError``. A backend named ``MODULE:CLASS`` is any such class, made with the node's
parameters (the simulation's is ``sim.camera:SimCamera``, launch/pel_scan.toml). The genicam
backend on Aravis (``nodes/camera/aravis.py``) also has ``capture_all`` (every camera
triggered together) and ``reconnect``, and its shots carry the camera's serial, pixel format,
Bayer pattern, trigger time and device frame id.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from nodes.lib.cameras import CameraError, CameraTimeout, load_backend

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
        return {
            "bayer": img,
            "exposure_us": float(m.get("exposure_us", 0.0)),
            "gain": float(m.get("gain", 1.0)),
        }


class HarvestersBackend:
    """GigE Vision / USB3 Vision cameras through harvesters and a vendor's GenTL producer
    (.cti), each opened by its serial number and triggered by software per capture."""

    def __init__(self, producer: str, serials: dict[str, str], timeout_s: float = 2.0):
        if not Path(producer).is_file():
            raise CameraError(f"genicam backend: GenTL producer file not found: {producer}")
        try:
            from harvesters.core import Harvester
        except ImportError:
            raise CameraError(
                "genicam backend: the 'harvesters' package is not installed "
                "(pip install harvesters), needed with a GenTL producer"
            ) from None
        self.h = Harvester()
        self.h.add_file(producer)
        self.h.update()
        have = [d.serial_number for d in self.h.device_info_list]
        missing = [f"{c} (serial {s})" for c, s in serials.items() if s not in have]
        if missing:
            raise CameraError(
                f"genicam backend: camera(s) not found through {producer}: "
                f"{', '.join(missing)}; found serials {have}"
            )
        self.cameras, self.serials, self.timeout_s = list(serials), dict(serials), timeout_s
        self.ia = {c: self.h.create({"serial_number": s}) for c, s in serials.items()}
        for ia in self.ia.values():
            nm = ia.remote_device.node_map
            nm.TriggerSelector.value = "FrameStart"
            nm.TriggerMode.value = "On"
            nm.TriggerSource.value = "Software"
            ia.start()

    def capture(self, camera: str, station: int, x_measured) -> dict:
        from genicam.gentl import TimeoutException

        ia = self.ia[camera]
        nm = ia.remote_device.node_map
        while (b := ia.try_fetch(timeout=0.0)) is not None:  # stale frames: not this trigger
            b.queue()
        nm.TriggerSoftware.execute()
        try:
            with ia.fetch(timeout=self.timeout_s) as buf:
                c = buf.payload.components[0]
                img = np.array(c.data, copy=True).reshape(c.height, c.width)
        except TimeoutException:
            raise CameraTimeout(f"{camera}: no image within {self.timeout_s} s") from None
        from nodes.camera.aravis import pixel_layout

        lay = pixel_layout(str(nm.PixelFormat.value))
        return {
            "bayer": img,
            "exposure_us": float(nm.ExposureTime.value),
            "gain": float(nm.Gain.value),
            "serial": self.serials[camera],
            "pixel_format": lay.name,
            "bayer_pattern": lay.pattern,
            "bits": lay.bits,
        }

    def close(self) -> None:
        for ia in self.ia.values():
            ia.destroy()
        self.h.reset()


def _serials(params: dict, rig) -> dict[str, str]:
    """Camera name -> serial for the genicam backend, from the calibration and ``serials``."""
    if rig is None:
        raise CameraError(
            "genicam backend: param 'calibration' is required (the cameras, "
            "their sizes and serial numbers)"
        )
    names = list(params["cameras"]) or rig.names
    out = {}
    for c in names:
        s = params["serials"].get(c) or rig.camera(c).serial
        if not s:
            raise CameraError(
                f'genicam backend: camera {c} has no serial: set "serial" in '
                f'the calibration or the param serials = {{{c} = "..."}}'
            )
        out[c] = str(s)
    return out


def make_backend(params: dict, rig=None, log=None):
    """The backend named by ``params["backend"]``; ``rig`` the calibration (genicam: cameras,
    sizes, serials)."""
    kind = params["backend"]
    if ":" in kind:
        return load_backend(kind, params)
    if kind == "folder":
        return FolderBackend(params["folder"])
    if kind == "genicam":
        serials = _serials(params, rig)
        if params["producer"]:
            return HarvestersBackend(params["producer"], serials, params["frame_timeout"])
        from nodes.camera.aravis import AravisBackend, GigeSettings

        s = GigeSettings(
            trigger=params["trigger"],
            pixel_format=params["pixel_format"],
            exposure_us=params["exposure_us"],
            gain=params["gain"],
            packet_size=params["packet_size"],
            packet_resend=params["packet_resend"],
            stream_buffers=params["stream_buffers"],
            frame_timeout_s=params["frame_timeout"],
            start_timeout_s=params["start_timeout"],
            extra=dict(params["features"]),
        )
        sizes = {c: (rig.camera(c).width, rig.camera(c).height) for c in serials}
        return AravisBackend(serials, sizes, s, log)
    raise CameraError(f"unknown camera backend {kind!r} (folder | genicam | MODULE:CLASS)")
