"""GigE Vision / USB3 Vision cameras through Aravis (GenICam), triggered at each station.

Each camera of the calibration is opened by its serial number (or, failing that, by what
Aravis also accepts as a name: the user-defined name, the MAC or IP address), never by
enumeration order; missing cameras are an error naming them, extra ones a warning.
A camera runs in trigger mode (``TriggerSelector=FrameStart``, ``TriggerMode=On``, source
``Software`` or a line); a station's capture flushes what the stream holds, triggers every
camera, then takes from each the first complete frame that is newer than anything it
returned before (frame id, wrap-aware) and was exposed after the trigger (device
timestamp). Incomplete frames (lost packets that were not resent) are never returned:
the capture of that camera fails with ``CameraTimeout`` and the node triggers it again.

Aravis comes from Debian (``gir1.2-aravis-0.8``) through PyGObject (``gi``).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from nodes.lib.aravis import AravisUnavailable, load_aravis
from nodes.lib.cameras import CameraError, CameraTimeout


class CameraLost(CameraError):
    """A camera does not answer on its control channel (unplugged, powered off, crashed)."""


@dataclass(frozen=True)
class PixelLayout:
    """What a GenICam ``PixelFormat`` puts in a buffer: ``pattern`` is the Bayer cell
    (``RGGB``, ``GRBG``, ``GBRG``, ``BGGR``; "" for a gray camera), ``bits`` the significant
    bits of each pixel, ``dtype`` its container (unpacked, little-endian)."""

    name: str
    pattern: str
    bits: int
    dtype: type


_PATTERNS = {"RG": "RGGB", "GR": "GRBG", "GB": "GBRG", "BG": "BGGR"}


def pixel_layout(name: str) -> PixelLayout:
    """The layout of PFNC pixel format ``name`` (Mono8/10/12/14/16, Bayer{RG,GR,GB,BG}8/10/
    12/14/16); ``CameraError`` for packed, colour or other formats."""
    base, bits = name, 0
    for b in (16, 14, 12, 10, 8):
        if name.endswith(str(b)):
            base, bits = name[: -len(str(b))], b
            break
    if bits and base == "Mono":
        return PixelLayout(name, "", bits, np.uint8 if bits == 8 else np.uint16)
    if bits and base.startswith("Bayer") and base[5:] in _PATTERNS:
        return PixelLayout(name, _PATTERNS[base[5:]], bits, np.uint8 if bits == 8 else np.uint16)
    raise CameraError(
        f"pixel format {name!r} is not supported: use an unpacked Mono or Bayer "
        f"format (Mono8, Mono16, BayerRG8, BayerGB12, ...)"
    )


def frame_id_newer(fid: int, last: int | None) -> bool:
    """True when frame id ``fid`` comes after ``last``. GigE Vision 1.x block ids are 16
    bit and wrap (to 1, or to 0 on some devices); 2.x's extended ids are 64 bit."""
    if last is None:
        return True
    if fid <= 0xFFFF and last <= 0xFFFF:
        return 0 < (fid - last) % 0x10000 < 0x8000
    return fid > last


@dataclass
class GigeSettings:
    """Acquisition settings for every camera; 0 / "" / negative keep the camera's own."""

    trigger: str = "software"  # software, or a line: line0, line1 (hardware trigger)
    pixel_format: str = ""
    exposure_us: float = 0.0
    gain: float = -1.0
    packet_size: int = 0  # GigE: 0 negotiates the largest that passes
    packet_resend: bool = True
    stream_buffers: int = 4
    frame_timeout_s: float = 2.0  # trigger to complete frame
    frame_retention_ms: float = 200.0  # GigE: a frame missing packets this long is incomplete
    start_timeout_s: float = 10.0  # cameras still booting at start
    extra: dict = field(default_factory=dict)  # GenICam feature -> value, set as given


class AravisCamera:
    """One camera, opened by serial and configured; streams into its own buffers.

    Guarantee: ``take`` returns only a complete frame of the configured size and pixel
    format whose frame id is newer than every frame returned before and whose device
    timestamp, on the host clock, is not before the trigger."""

    def __init__(
        self,
        Aravis,
        name: str,
        serial: str,
        device_id: str,
        size: tuple[int, int],
        s: GigeSettings,
        log: logging.Logger,
    ):
        self.A, self.name, self.serial, self.device_id, self.log = (
            Aravis,
            name,
            serial,
            device_id,
            log,
        )
        self.last_id: int | None = None
        self.last_ts = -1
        self.offset_ns: int | None = None  # min(host receive - device stamp) seen
        self.counts = {"frames": 0, "incomplete": 0, "stale": 0, "timeouts": 0}
        try:
            self.cam = Aravis.Camera.new(device_id)
            self._configure(size, s)
        except CameraError:
            raise
        except Exception as e:
            raise CameraLost(
                f"camera {name} (serial {serial}): cannot open/configure {device_id}: {_text(e)}"
            ) from None

    def _configure(self, size, s: GigeSettings) -> None:
        cam, A = self.cam, self.A
        self.device_serial = cam.get_device_serial_number()
        cam.stop_acquisition()
        if s.pixel_format:
            have = list(cam.dup_available_pixel_formats_as_strings())
            if s.pixel_format not in have:
                raise CameraError(
                    f"camera {self.name} (serial {self.serial}): pixel format "
                    f"{s.pixel_format!r} not available (has {have})"
                )
            cam.set_pixel_format_from_string(s.pixel_format)
        self.layout = pixel_layout(cam.get_pixel_format_as_string())
        w, h = size
        if w and h:
            wb, hb = cam.get_width_bounds(), cam.get_height_bounds()
            if not (wb[0] <= w <= wb[1] and hb[0] <= h <= hb[1]):
                raise CameraError(
                    f"camera {self.name} (serial {self.serial}): the calibration's "
                    f"{w}x{h} does not fit its sensor (width {wb}, height {hb})"
                )
            cam.set_region(0, 0, w, h)
        reg = cam.get_region()
        self.width, self.height = int(reg[2]), int(reg[3])
        if w and h and (self.width, self.height) != (w, h):
            raise CameraError(
                f"camera {self.name} (serial {self.serial}): asked for {w}x{h}, "
                f"the camera set {self.width}x{self.height}"
            )
        if s.exposure_us > 0:
            cam.set_exposure_time(float(s.exposure_us))
        if s.gain >= 0:
            cam.set_gain(float(s.gain))
        for k, v in s.extra.items():
            self._set_feature(k, v)
        sources = list(cam.dup_available_trigger_sources())
        want = {x.lower(): x for x in sources}.get(s.trigger.lower())
        if want is None:
            raise CameraError(
                f"camera {self.name} (serial {self.serial}): trigger source "
                f"{s.trigger!r} not available (has {sources})"
            )
        cam.set_trigger(want)  # FrameStart, TriggerMode On, this source, rising edge
        self.software = want == "Software"
        if cam.is_gv_device():
            if s.packet_size > 0:
                cam.gv_set_packet_size(int(s.packet_size))
            else:
                cam.gv_auto_packet_size()
        self.exposure_us = float(cam.get_exposure_time())
        self.gain = float(cam.get_gain()) if cam.is_gain_available() else 0.0
        self.packet_size = int(cam.gv_get_packet_size()) if cam.is_gv_device() else 0
        self.stream = cam.create_stream(None, None)
        if self.stream is None:
            raise CameraLost(f"camera {self.name} (serial {self.serial}): no stream")
        if cam.is_gv_device():
            st = self.stream
            st.set_property(
                "packet-resend",
                A.GvStreamPacketResend.ALWAYS if s.packet_resend else A.GvStreamPacketResend.NEVER,
            )
            # a socket buffer of a whole frame: a busy host drops no packet it could have read
            st.set_property("socket-buffer", A.GvStreamSocketBuffer.AUTO)
            st.set_property("frame-retention", int(s.frame_retention_ms * 1000))
        payload = cam.get_payload()
        self.payload = payload
        for _ in range(max(2, s.stream_buffers)):
            self.stream.push_buffer(A.Buffer.new_allocate(payload))
        cam.start_acquisition()

    def _set_feature(self, k: str, v) -> None:
        dev = self.cam.get_device()
        if isinstance(v, bool):
            dev.set_boolean_feature_value(k, v)
        elif isinstance(v, int):
            dev.set_integer_feature_value(k, v)
        elif isinstance(v, float):
            dev.set_float_feature_value(k, v)
        else:
            dev.set_string_feature_value(k, str(v))

    def flush(self) -> int:
        """Give back every buffer the stream holds (frames from before this trigger)."""
        n = 0
        while (b := self.stream.try_pop_buffer()) is not None:
            if b.get_status() == self.A.BufferStatus.SUCCESS:
                self._note(b)
            self.stream.push_buffer(b)
            n += 1
        self.counts["stale"] += n
        return n

    def _note(self, b) -> None:
        fid, ts = int(b.get_frame_id()), int(b.get_timestamp())
        if frame_id_newer(fid, self.last_id):
            self.last_id = fid
        self.last_ts = max(self.last_ts, ts)

    def fire(self) -> int:
        """Flush, then trigger (software) or arm (hardware line); returns the host time, ns."""
        self.flush()
        t = time.time_ns()
        if self.software:
            try:
                self.cam.software_trigger()
            except Exception as e:
                raise CameraLost(
                    f"camera {self.name} (serial {self.serial}) not answering: {_text(e)}"
                ) from None
        return t

    def take(self, trigger_ns: int, deadline: float) -> dict:
        """The frame of the trigger at ``trigger_ns`` (host clock, ns), waiting until
        ``deadline`` (monotonic s)."""
        A = self.A
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                self.counts["timeouts"] += 1
                raise CameraTimeout(
                    f"camera {self.name} (serial {self.serial}): no frame within the frame timeout"
                )
            b = self.stream.timeout_pop_buffer(max(1, int(left * 1e6)))
            if b is None:
                continue
            status = b.get_status()
            if status != A.BufferStatus.SUCCESS:
                self.stream.push_buffer(b)
                self.counts["incomplete"] += 1
                raise CameraTimeout(
                    f"camera {self.name} (serial {self.serial}): incomplete frame "
                    f"{b.get_frame_id()} ({status.value_nick})"
                )
            fid, ts, sys_ts = (
                int(b.get_frame_id()),
                int(b.get_timestamp()),
                int(b.get_system_timestamp()),
            )
            off = sys_ts - ts
            est = ts + min(off, self.offset_ns if self.offset_ns is not None else off)
            if not frame_id_newer(fid, self.last_id) or ts <= self.last_ts or est < trigger_ns:
                self.log.warning(
                    "camera %s: dropped stale frame %d (last %s)", self.name, fid, self.last_id
                )
                self._note(b)
                self.stream.push_buffer(b)
                self.counts["stale"] += 1
                continue
            self.offset_ns = off if self.offset_ns is None else min(self.offset_ns, off)
            w, h, pf = b.get_image_width(), b.get_image_height(), b.get_image_pixel_format()
            data = b.get_data()
            self.stream.push_buffer(b)
            lay = self.layout
            need = w * h * np.dtype(lay.dtype).itemsize
            if (w, h) != (self.width, self.height) or len(data) < need:
                raise CameraError(
                    f"camera {self.name} (serial {self.serial}): frame {fid} is "
                    f"{w}x{h} with {len(data)} bytes, "
                    f"expected {self.width}x{self.height} {lay.name}"
                )
            img: np.ndarray = np.frombuffer(data, lay.dtype, count=w * h).reshape(h, w)
            self.last_id, self.last_ts = fid, ts
            self.counts["frames"] += 1
            return {
                "bayer": img,
                "exposure_us": self.exposure_us,
                "gain": self.gain,
                "serial": self.device_serial,
                "pixel_format": lay.name,
                "bayer_pattern": lay.pattern,
                "bits": lay.bits,
                "trigger_ns": int(trigger_ns),
                "device_frame_id": fid,
                "device_stamp_ns": ts,
                "pixel_format_code": int(pf),
                "received_ns": time.time_ns(),
            }

    def close(self, answering: bool = True) -> None:
        """Stop and let go; a camera that does not answer is not told (each command would
        wait for the GVCP timeout) and its objects are finalised in a thread of their own,
        since tearing down a lost device's stream and control channel also waits on it."""
        if answering:
            try:
                self.cam.stop_acquisition()
            except Exception:  # it stopped answering just now: let go all the same
                answering = False
        objs = [self.stream, self.cam]
        self.stream = self.cam = None
        if not answering:
            threading.Thread(target=objs.clear, name=f"release-{self.name}", daemon=True).start()


_GVCP_CCP = 0x0A00  # GigE Vision bootstrap register: control channel privilege


def _text(e: Exception) -> str:
    return getattr(e, "message", None) or str(e)


class AravisBackend:
    """The rig's cameras over Aravis: ``serials`` maps camera name -> serial (or name/
    address Aravis can open), ``sizes`` camera name -> (width, height) (0, 0 keeps).

    Guarantee: after construction every camera is open, configured and has delivered a
    test frame; ``capture_all`` returns per camera a frame taken after its trigger or the
    error that prevented it (``CameraTimeout``: try again; ``CameraLost``: reconnect)."""

    def __init__(
        self,
        serials: dict[str, str],
        sizes: dict[str, tuple[int, int]],
        settings: GigeSettings,
        log: logging.Logger | None = None,
    ):
        try:
            self.A = load_aravis()
        except AravisUnavailable as e:
            raise CameraError(str(e)) from None
        self.log = log or logging.getLogger("camera.aravis")
        self.serials, self.sizes, self.s = dict(serials), dict(sizes), settings
        self.cameras = list(serials)
        dup = {v for v in serials.values() if list(serials.values()).count(v) > 1}
        if dup:
            raise CameraError(
                f"genicam backend: serial(s) {sorted(dup)} given to more than one camera"
            )
        end = time.monotonic() + settings.start_timeout_s
        while True:
            found, missing, extra = self.discover(self.cameras)
            if not missing or time.monotonic() > end:
                break
            time.sleep(0.5)
        if missing:
            seen = ", ".join(f"{d} (serial {s})" for d, s in self._listing) or "none"
            raise CameraError(
                "genicam backend: camera(s) not found: "
                + ", ".join(f"{c} (serial {serials[c]})" for c in missing)
                + f"; on the network: {seen}"
            )
        if extra:
            self.log.warning(
                "cameras on the network that are not in the calibration: %s",
                ", ".join(f"{d} (serial {s})" for d, s in extra),
            )
        self.cams: dict[str, AravisCamera] = {}
        try:
            for c in self.cameras:
                self.cams[c] = self._open(c, found[c])
        except CameraError:
            self.close()
            raise

    def discover(self, names: list[str]):
        """(found: name -> device id, missing names, extra (device id, serial))."""
        A = self.A
        A.update_device_list()
        self._listing = [
            (A.get_device_id(i), A.get_device_serial_nbr(i)) for i in range(A.get_n_devices())
        ]
        by_serial = {s: d for d, s in self._listing}
        found, missing = {}, []
        for c in names:
            want = self.serials[c]
            twins = [d for d, s in self._listing if s == want]
            if len(twins) > 1:
                raise CameraError(
                    f"genicam backend: serial {want} of camera {c} is on "
                    f"{len(twins)} devices: {', '.join(twins)}"
                )
            if want in by_serial:
                found[c] = by_serial[want]
            elif want in {d for d, _ in self._listing}:
                found[c] = want
            else:
                try:  # Aravis also opens by user-defined name, MAC or IP address
                    cam = A.Camera.new(want)
                    found[c] = cam.get_device_id()
                    del cam
                except Exception:
                    missing.append(c)
        claimed = set(found.values()) | {d for d, s in self._listing if s in self.serials.values()}
        extra = [(d, s) for d, s in self._listing if d not in claimed]
        return found, missing, extra

    def _open(self, c: str, device_id: str) -> AravisCamera:
        cam = AravisCamera(
            self.A, c, self.serials[c], device_id, self.sizes.get(c, (0, 0)), self.s, self.log
        )
        if cam.software:  # a test frame: it streams, and its clock offset is known
            try:
                cam.take(cam.fire(), time.monotonic() + self.s.frame_timeout_s)
            except CameraTimeout as e:
                self.log.warning("camera %s: test frame: %s", c, e)
        self.log.info(
            "camera %s: serial %s (%s), %dx%d %s, exposure %.0f us, gain %.2f, "
            "trigger %s, packet size %d",
            c,
            cam.serial,
            device_id,
            cam.width,
            cam.height,
            cam.layout.name,
            cam.exposure_us,
            cam.gain,
            self.s.trigger,
            cam.packet_size,
        )
        return cam

    def capture_all(self, names: list[str], station: int) -> tuple[dict, dict]:
        """Trigger ``names`` together and take each one's frame: (shots, errors) by name."""
        shots, errors, fired = {}, {}, {}
        for c in names:
            try:
                fired[c] = self.cams[c].fire()
            except CameraError as e:
                errors[c] = e
        deadline = time.monotonic() + self.s.frame_timeout_s
        for c, t in fired.items():
            try:
                shots[c] = self.cams[c].take(t, deadline)
            except CameraError as e:
                errors[c] = e
        for c, err in list(errors.items()):
            if isinstance(err, CameraTimeout) and not self.answers(c):
                errors[c] = CameraLost(
                    f"camera {c} (serial {self.serials[c]}) not answering ({err})"
                )
        return shots, errors

    def capture(self, camera: str, station: int, x_measured) -> dict:
        shots, errors = self.capture_all([camera], station)
        if camera in errors:
            raise errors[camera]
        return shots[camera]

    def answers(self, c: str) -> bool:
        """The camera answers on its control channel and is still ours: a GigE camera that
        restarted answers register reads but no longer streams to us, and says so by its
        control channel privilege register (CCP) holding no controller."""
        try:
            cam = self.cams[c].cam
            if cam.is_gv_device():
                return bool(cam.get_device().read_register(_GVCP_CCP) & 0x3)
            cam.get_exposure_time()
            return True
        except Exception:  # KeyError (not open) or a GVCP timeout: not answering
            return False

    def reconnect(self, c: str) -> bool:
        """Open camera ``c`` again (after it was lost); True when it is back."""
        old = self.cams.pop(c, None)
        if old is not None:
            old.close(answering=False)
        found, missing, _ = self.discover([c])
        if missing:
            return False
        try:
            self.cams[c] = self._open(c, found[c])
            return True
        except CameraError as e:
            self.log.warning("camera %s: not back yet: %s", c, e)
            return False

    def stats(self) -> dict:
        return {c: dict(cam.counts) for c, cam in self.cams.items()}

    def close(self) -> None:
        for c, cam in self.cams.items():
            cam.close(self.answers(c))
        self.cams.clear()
