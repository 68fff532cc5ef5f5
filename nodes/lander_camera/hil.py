"""Hardware-in-the-loop: pose requests in, the image for exactly that pose and time out.

The protocol is specified for clients in any language in ``PROTOCOL.md`` (next to this
file): one msgpack map per request, one per reply, over a ZeroMQ ROUTER bound on the node's
``hil_endpoint`` (``launch/hil.toml``: tcp://127.0.0.1:5570). The same request bodies also
reach the node through regolab's service ``lander_camera/render`` (``HilClient`` with a run
directory); both go through ``HilServer.handle``. Every reply frame is also published as a
``lander_image`` on ``lander/images``, its header's ``frame_id`` naming the frame of its R, C.
"""

from __future__ import annotations

import logging
import math
import os
from collections import OrderedDict
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from nodes.runtime.sched import normal, realtime

from .camera import PinholeCamera
from .frames import FRAMES, SITE_ENU, FrameError, SiteFrame, check_frame
from .photometry import Sensor
from .render import Frame, Renderer
from .scene import SceneError, relight

log = logging.getLogger("regolab.lander_camera")

PROTOCOL_VERSION = 1
REQUEST_FIELDS = (
    "op",
    "protocol",
    "request_id",
    "t",
    "frame",
    "R",
    "q",
    "C",
    "with_range",
    "sun",
    "camera",
    "exposure_s",
    "layers",
    "hazard_slope_deg",
    "hazard_size_m",
)
CAMERA_FIELDS = (
    "width",
    "height",
    "fov_deg",
    "dist",
    "psf_sigma_px",
    "read_noise_e",
    "full_well_e",
    "bit_depth",
    "gain_dn_per_e",
    "e_per_if_s",
    "noise",
)
SUN_FIELDS = ("az_deg", "el_deg", "dir", "epoch_tdb_s")
OPS = ("render", "info")
MAX_PIXELS = 4096 * 4096


class RequestError(ValueError):
    """A request the server cannot answer with a picture; the text says what is wrong."""


@dataclass
class PoseRequest:
    """A checked render request; R, C as given, in ``frame``."""

    t: float
    request_id: int
    R: np.ndarray
    C: np.ndarray
    frame: str
    with_range: bool = True
    sun: dict | None = None
    camera: dict | None = None
    exposure_s: float | None = None
    layers: tuple = ()
    hazard_slope_deg: float = 10.0
    hazard_size_m: float = 0.3


def _unknown(d: dict, known, where: str) -> None:
    extra = sorted(str(k) for k in d if k not in known)
    if extra:
        raise RequestError(
            f"unknown field{'s' if len(extra) > 1 else ''} {', '.join(map(repr, extra))} "
            f"in {where} (known: {', '.join(known)})"
        )


def _number(v, name: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise RequestError(f"{name} must be a finite number, got {v!r}")
    return float(v)


def _vector(v, n: int, name: str) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise RequestError(f"{name} must be {n} numbers, got {v!r}") from None
    if a.size != n or isinstance(v, (str, bytes)):
        raise RequestError(f"{name} must be {n} numbers, got {v!r}")
    if not np.all(np.isfinite(a)):
        raise RequestError(f"{name} must be finite, got {a.ravel().tolist()}")
    return a


def rotation_from_quaternion(q) -> np.ndarray:
    """R (3x3) of the unit quaternion q = (w, x, y, z), Hamilton convention: R v = q v q*."""
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quaternion_from_rotation(R: np.ndarray) -> list[float]:
    """(w, x, y, z), w >= 0, of the rotation matrix R (the inverse of
    ``rotation_from_quaternion``)."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    s = -1.0 if w < 0 else 1.0
    return [s * float(w), s * float(x), s * float(y), s * float(z)]


def parse_request(body, default_frame: str = SITE_ENU) -> PoseRequest:
    """A render request body checked field by field (nothing about the terrain yet)."""
    if not isinstance(body, dict):
        raise RequestError(f"a request must be a map, got {type(body).__name__}")
    _unknown(body, REQUEST_FIELDS, "the request")
    if "t" not in body:
        raise RequestError("the request needs t (s), R (3x3) or q (w x y z), and C (3, m)")
    t = _number(body["t"], "t")
    rid = body.get("request_id", 0)
    if isinstance(rid, bool) or not isinstance(rid, int) or not -(2**63) <= rid < 2**63:
        raise RequestError(f"request_id must be an integer, got {rid!r}")
    frame = body.get("frame", default_frame)
    try:
        check_frame(frame)
    except FrameError as e:
        raise RequestError(str(e)) from None
    if ("R" in body) == ("q" in body):
        raise RequestError(
            "give the attitude as exactly one of R (3x3, row-major) and q (w, x, y, z)"
        )
    if "R" in body:
        R = _vector(body["R"], 9, "R").reshape(3, 3)
        err = float(np.abs(R @ R.T - np.eye(3)).max())
        if err > 1e-6 or np.linalg.det(R) < 0:
            raise RequestError(
                f"R is not a rotation matrix: max |R R^T - I| = {err:.3g} "
                f"(limit 1e-6), det = {np.linalg.det(R):.6g}"
            )
    else:
        q = _vector(body["q"], 4, "q")
        nq = float(np.linalg.norm(q))
        if abs(nq - 1.0) > 1e-6:
            raise RequestError(f"q must be a unit quaternion (w, x, y, z), |q| = {nq:.9g}")
        R = rotation_from_quaternion(q / nq)
    if "C" not in body:
        raise RequestError("the request needs C, the camera centre (3 numbers, m)")
    C = _vector(body["C"], 3, "C")
    wr = body.get("with_range", True)
    if not isinstance(wr, bool):
        raise RequestError(f"with_range must be true or false, got {wr!r}")
    sun = body.get("sun")
    if sun is not None:
        if not isinstance(sun, dict):
            raise RequestError(f"sun must be a map ({', '.join(SUN_FIELDS)}), got {sun!r}")
        _unknown(sun, SUN_FIELDS, "sun")
        if set(sun) not in ({"az_deg", "el_deg"}, {"dir"}, {"epoch_tdb_s"}):
            raise RequestError(
                "sun needs exactly one of: az_deg and el_deg (site_enu), dir (3, the "
                "request's frame), epoch_tdb_s (TDB s past J2000)"
            )
    cam = body.get("camera")
    if cam is not None:
        if not isinstance(cam, dict):
            raise RequestError(f"camera must be a map ({', '.join(CAMERA_FIELDS)}), got {cam!r}")
        _unknown(cam, CAMERA_FIELDS, "camera")
    exp = body.get("exposure_s", None)
    if exp == "auto":
        exp = None
    elif exp is not None:
        exp = _number(exp, "exposure_s")
        if not exp > 0:
            raise RequestError(f'exposure_s must be > 0 s or "auto", got {exp}')
    layers = body.get("layers", [])
    if not isinstance(layers, (list, tuple)) or not all(isinstance(x, str) for x in layers):
        raise RequestError(f"layers must be a list of names, got {layers!r}")
    from .truth import HAZARD_SIZE_M, HAZARD_SLOPE_DEG, LAYERS

    bad = [x for x in layers if x not in LAYERS]
    if bad:
        raise RequestError(
            f"unknown truth layer{'s' if len(bad) > 1 else ''} {', '.join(map(repr, bad))} "
            f"(known: {', '.join(LAYERS)})"
        )
    hz = _number(body.get("hazard_slope_deg", HAZARD_SLOPE_DEG), "hazard_slope_deg")
    hs = _number(body.get("hazard_size_m", HAZARD_SIZE_M), "hazard_size_m")
    return PoseRequest(
        t, int(rid), R, C, frame, wr, sun, cam, exp, tuple(dict.fromkeys(layers)), hz, hs
    )


def pack_array(a: np.ndarray) -> dict:
    """An array as a msgpack-able dict (little-endian, row-major); ``data`` a view on the
    array (msgpack copies it once, straight into the message)."""
    a = np.ascontiguousarray(a)
    if a.dtype.byteorder == ">":
        a = a.astype(a.dtype.newbyteorder("<"))
    return {"dtype": a.dtype.name, "shape": list(a.shape), "data": a.data.cast("B")}


def unpack_array(d: dict) -> np.ndarray:
    return np.frombuffer(d["data"], dtype=np.dtype(d["dtype"]).newbyteorder("<")).reshape(
        d["shape"]
    )


def image_fields(
    f: Frame, request_id: int, frame: str = SITE_ENU, site_frame: SiteFrame | None = None
) -> tuple[dict, dict]:
    """(fields, arrays) of the ``lander_image`` message of a frame, its R and C in ``frame``
    (``site_frame`` converts them when that is not the scene's site_enu)."""
    R, C = f.R, f.C
    if frame != SITE_ENU:
        if site_frame is None:
            raise FrameError(f"poses in {frame} need the site's frame")
        R, C = site_frame.pose_to(frame, R, C)
    return (
        {
            "t": f.t,
            "request_id": int(request_id),
            "altitude_m": f.altitude_m,
            "render_s": f.render_s,
        },
        {"image": f.image, "range": f.range, "R": R, "C": C},
    )


def check_pose(scene, C: np.ndarray) -> float:
    """The camera's altitude above the finest terrain under it (m), or a ``RequestError``
    for a camera outside the tiles or below / inside the terrain (C in site_enu)."""
    x, y, z = (float(v) for v in C)
    if scene.layer_at(x, y) < 0:
        boxes = np.array([L.box for L in scene.layers])
        raise RequestError(
            f"camera at x={x:.1f}, y={y:.1f} m (site_enu) is outside the tiles "
            f"(x {boxes[:, 0].min():.1f} .. {boxes[:, 1].max():.1f}, "
            f"y {boxes[:, 2].min():.1f} .. {boxes[:, 3].max():.1f} m)"
        )
    ground = float(scene.height(x, y))
    if not z > ground:
        raise RequestError(
            f"camera {ground - z:.2f} m below the terrain: z = {z:.2f} m, ground {ground:.2f} m "
            f"at x={x:.1f}, y={y:.1f} m (site_enu); it must be above the surface"
        )
    return z - ground


class HilServer:
    """Answers HIL requests (render, info) for one tile set.

    Guarantee: a reply with a picture is the frame of exactly the requested pose, time, sun
    and camera; anything it cannot render that way raises ``RequestError`` naming the field.
    Scenes under other suns and renderers of other cameras are kept for the next requests
    (the few most recent). ``stones``: the site's stones (``truth.stones_in_crs``) for the
    hazard layer, None when the feature list is not known; ``landing_sites``: the outlines
    of ``truth.landing_sites_in_crs`` for the landing_site layer.
    """

    def __init__(
        self,
        renderer: Renderer,
        default_frame: str = SITE_ENU,
        keep: int = 3,
        stones: np.ndarray | None = None,
        landing_sites: list | None = None,
        realtime_priority: int = 0,
    ):
        self.base = renderer
        # each render after the first at SCHED_FIFO (0 = never): the first loads the kernels,
        # and what lies between renders (a relight, packing a reply) stays at the nice
        self.realtime_priority = int(realtime_priority)
        self.stones = stones
        self.landing_sites = landing_sites
        self.default_frame = check_frame(default_frame)
        self.keep = int(keep)
        s = renderer.scene
        self._scenes: OrderedDict = OrderedDict(
            {(round(s.sun_az_deg, 6), round(s.sun_el_deg, 6)): s}
        )
        self._renderers: OrderedDict = OrderedDict()
        self.last_request_id = 0
        self.frames = 0  # rendered so far
        self._realtime_said = False

    @contextmanager
    def _render_section(self):
        """A render on the real-time scheduler (``nodes.runtime.sched``) and back, or at the
        nice: before the first frame, with ``realtime_priority`` 0, or where the class is not
        permitted (a warning, once)."""
        if self.realtime_priority <= 0 or self.frames == 0:
            yield
            return
        try:
            realtime(self.realtime_priority)
        except PermissionError:
            normal()  # any thread it did move
            log.warning(
                "param realtime_priority: SCHED_FIFO %d not permitted (needs root or "
                "CAP_SYS_NICE); rendering at nice %d",
                self.realtime_priority,
                os.getpriority(os.PRIO_PROCESS, 0),
            )
            self.realtime_priority = 0
            yield
            return
        if not self._realtime_said:
            log.info("rendering on SCHED_FIFO at priority %d", self.realtime_priority)
            self._realtime_said = True
        try:
            yield
        finally:
            normal()

    @property
    def scene(self):
        return self.base.scene

    def site_frame(self, frame: str) -> SiteFrame | None:
        if frame == SITE_ENU:
            return None
        try:
            return self.scene.site_frame
        except FrameError as e:
            raise RequestError(f"frame {frame}: {e}") from None

    def camera_defaults(self) -> dict:
        c, s = self.base.camera, self.base.sensor
        fov = math.degrees(2.0 * math.atan(0.5 * c.width / float(c.K[0, 0])))
        return {
            "width": c.width,
            "height": c.height,
            "fov_deg": fov,
            "dist": c.dist.tolist(),
            "psf_sigma_px": s.psf_sigma_px,
            "read_noise_e": s.read_noise_e,
            "full_well_e": s.full_well_e,
            "bit_depth": s.bit_depth,
            "gain_dn_per_e": s.dn_per_e,
            "e_per_if_s": s.e_per_if_s,
            "noise": s.noise,
        }

    def _scene_for(self, az: float, el: float):
        key = (round(az % 360.0, 6), round(el, 6))
        s = self._scenes.get(key)
        if s is None:
            try:
                s = relight(self.scene, key[0], key[1])
            except SceneError as e:
                raise RequestError(f"sun: {e}") from None
            self._scenes[key] = s
            while len(self._scenes) > self.keep:
                self._scenes.popitem(last=False)
        self._scenes.move_to_end(key)
        return s

    def _sun(self, req: PoseRequest, sf: SiteFrame | None) -> tuple[float, float]:
        s = self.scene
        if req.sun is None:
            return s.sun_az_deg, s.sun_el_deg
        if "epoch_tdb_s" in req.sun:
            from .ephemeris import sun_direction_body_fixed

            try:
                d = sun_direction_body_fixed(_number(req.sun["epoch_tdb_s"], "sun.epoch_tdb_s"))
                d = d @ self.scene.site_frame.axes
            except FrameError as e:
                raise RequestError(
                    f"sun.epoch_tdb_s needs a tile set placed on the Moon: {e}"
                ) from None
            except ValueError as e:
                raise RequestError(f"sun: {e}") from None
            el = math.degrees(math.asin(max(-1.0, min(1.0, d[2]))))
            if not el > 0:
                raise RequestError(
                    f"sun.epoch_tdb_s: the sun is {el:.3f} deg high at the site then "
                    f"(below the horizon: not rendered)"
                )
            return math.degrees(math.atan2(d[0], d[1])) % 360.0, el
        if "dir" in req.sun:
            d = _vector(req.sun["dir"], 3, "sun.dir")
            n = float(np.linalg.norm(d))
            if n == 0:
                raise RequestError("sun.dir must not be zero")
            d = d / n
            if sf is not None:
                d = d @ sf.axes  # body-fixed -> site_enu (A^T d)
            return math.degrees(math.atan2(d[0], d[1])) % 360.0, math.degrees(
                math.asin(max(-1.0, min(1.0, d[2])))
            )
        return _number(req.sun["az_deg"], "sun.az_deg"), _number(req.sun["el_deg"], "sun.el_deg")

    def _renderer_for(self, scene, cam: dict | None) -> Renderer:
        b = self.base
        if not cam and scene is b.scene:
            return b
        d = self.camera_defaults()
        d.update(cam or {})
        try:
            for k in ("width", "height", "bit_depth"):
                if isinstance(d[k], bool) or not isinstance(d[k], int):
                    raise RequestError(f"camera.{k} must be an integer, got {d[k]!r}")
            if d["width"] * d["height"] > MAX_PIXELS:
                raise RequestError(
                    f"camera: {d['width']}x{d['height']} is more than {MAX_PIXELS} pixels"
                )
            if not isinstance(d["noise"], bool):
                raise RequestError(f"camera.noise must be true or false, got {d['noise']!r}")
            for k in (
                "fov_deg",
                "psf_sigma_px",
                "read_noise_e",
                "full_well_e",
                "gain_dn_per_e",
                "e_per_if_s",
            ):
                _number(d[k], f"camera.{k}")
            dist = tuple(_vector(d["dist"], 5, "camera.dist (k1 k2 p1 p2 k3)").tolist())
            sensor = Sensor(
                float(d["full_well_e"]),
                float(d["read_noise_e"]),
                d["bit_depth"],
                float(d["gain_dn_per_e"]),
                float(d["psf_sigma_px"]),
                float(d["e_per_if_s"]),
                d["noise"],
            )
            if cam and "gain_dn_per_e" not in cam and ("bit_depth" in cam or "full_well_e" in cam):
                sensor = replace(sensor, gain_dn_per_e=None)  # the default gain follows them
            key = (id(scene), d["width"], d["height"], float(d["fov_deg"]), dist, sensor)
            r = self._renderers.get(key)
            if r is None:
                camera = PinholeCamera.from_fov(d["width"], d["height"], float(d["fov_deg"]), dist)
                r = Renderer(
                    scene,
                    camera,
                    b.albedo,
                    b.exposure,
                    sensor.noise,
                    b.seed,
                    b.lod_bias,
                    b.block,
                    b.tile,
                    b.ambient,
                    sensor,
                )
                self._renderers[key] = r
                while len(self._renderers) > self.keep:
                    self._renderers.popitem(last=False)
            self._renderers.move_to_end(key)
            return r
        except ValueError as e:
            if isinstance(e, RequestError):
                raise
            raise RequestError(f"camera: {e}") from None

    def info(self, body: dict) -> dict:
        """The tile set and the defaults: where a client can put a camera."""
        _unknown(body, ("op", "protocol", "request_id", "frame"), "an info request")
        frame = body.get("frame", self.default_frame)
        try:
            check_frame(frame)
        except FrameError as e:
            raise RequestError(str(e)) from None
        s = self.scene
        x, y = float(s.site["x"]), float(s.site["y"])
        ground = [x, y, float(s.height(x, y))]
        boxes = np.array([L.box for L in s.layers])
        site = {"site_enu": ground}
        sf = self.site_frame(frame)
        site["C"] = sf.to_body_fixed(ground).tolist() if sf is not None else ground
        extra = {}
        try:
            site["lat_deg"], site["lon_deg"] = s.site_frame.lat_deg, s.site_frame.lon_deg
            extra["site_frame"] = s.site_frame.describe()
        except FrameError:
            pass
        from .truth import LAYERS

        return {
            "protocol": PROTOCOL_VERSION,
            "request_id": int(body.get("request_id", 0)),
            "frame": frame,
            "frames": list(FRAMES),
            "site": site,
            "bounds_site_enu": [
                float(boxes[:, 0].min()),
                float(boxes[:, 1].max()),
                float(boxes[:, 2].min()),
                float(boxes[:, 3].max()),
            ],
            "tiles": [
                {"name": L.name, "resolution_m": L.res, "box_site_enu": list(L.box)}
                for L in s.layers
            ],
            "sun": {"az_deg": s.sun_az_deg, "el_deg": s.sun_el_deg},
            "camera": self.camera_defaults(),
            "truth_layers": list(LAYERS),
            "request_fields": list(REQUEST_FIELDS),
            "camera_fields": list(CAMERA_FIELDS),
            **extra,
        }

    def handle(self, body) -> tuple[dict, Frame | None, str]:
        """(reply body, rendered frame or None, pose frame name) of one request."""
        if isinstance(body, dict) and body.get("protocol", PROTOCOL_VERSION) != PROTOCOL_VERSION:
            raise RequestError(
                f"protocol {body.get('protocol')!r} is not served (this is {PROTOCOL_VERSION})"
            )
        op = body.get("op", "render") if isinstance(body, dict) else "render"
        if op not in OPS:
            raise RequestError(f"op must be one of {', '.join(OPS)}, got {op!r}")
        if op == "info":
            return self.info(body), None, body.get("frame", self.default_frame)
        req = parse_request(body, self.default_frame)
        self.last_request_id = req.request_id
        sf = self.site_frame(req.frame)
        R, C = (req.R, req.C) if sf is None else sf.pose_from(req.frame, req.R, req.C)
        check_pose(self.scene, C)
        az, el = self._sun(req, sf)
        scene = self._scene_for(az, el) if req.sun is not None else self.scene
        r = self._renderer_for(scene, req.camera)
        try:
            with self._render_section():
                f = r.render(R, C, req.t, exposure_s=req.exposure_s)
        except ValueError as e:
            raise RequestError(str(e)) from None
        self.frames += 1
        fields, arrays = image_fields(f, req.request_id, req.frame, sf)
        sun_dir = scene.sun_vector if sf is None else sf.axes @ scene.sun_vector
        reply = {
            "protocol": PROTOCOL_VERSION,
            **fields,
            "frame": req.frame,
            "R": arrays["R"].tolist(),
            "q": quaternion_from_rotation(arrays["R"]),
            "C": arrays["C"].tolist(),
            "exposure_s": f.exposure_s,
            "full_scale_if": f.full_scale,
            "sun": {
                "az_deg": scene.sun_az_deg,
                "el_deg": scene.sun_el_deg,
                "dir": [float(v) for v in sun_dir],
            },
            "camera": {
                "width": r.camera.width,
                "height": r.camera.height,
                "K": r.camera.K.tolist(),
                "dist": r.camera.dist.tolist(),
                "max_dn": r.sensor.max_dn,
            },
            "image": pack_array(arrays["image"]),
        }
        if req.with_range:  # 4 MB at 1024x1024: optional for speed
            reply["range"] = pack_array(arrays["range"])
        if req.layers:
            from .truth import truth_layers

            reply["layers"] = {
                k: pack_array(v)
                for k, v in truth_layers(
                    r,
                    f,
                    req.layers,
                    sf,
                    req.hazard_slope_deg,
                    self.stones,
                    req.hazard_size_m,
                    self.landing_sites,
                ).items()
            }
        return reply, f, req.frame


def serve(
    renderer: Renderer, body: dict, default_frame: str = SITE_ENU
) -> tuple[dict, Frame | None, int, str]:
    """Render the pose of a request: (reply body, frame, request_id, pose frame name)."""
    rep, f, frame = HilServer(renderer, default_frame).handle(body)
    return rep, f, rep.get("request_id", 0), frame


def error_reply(e: Exception, body=None) -> dict:
    rid = body.get("request_id", 0) if isinstance(body, dict) else 0
    return {
        "ok": False,
        "protocol": PROTOCOL_VERSION,
        "error": str(e),
        "request_id": rid if isinstance(rid, int) and not isinstance(rid, bool) else 0,
    }


class HilClient:
    """Client side: ``HilClient(where).request(t, R, C)`` -> the reply with ``image``
    (uint16 HxW), ``range`` (float32 HxW) and any truth ``layers`` as arrays (read-only
    views on the reply); one connection for all requests. ``where``: an endpoint
    (``tcp://HOST:PORT`` of ``hil_endpoint``, the open protocol of PROTOCOL.md), or a run
    directory (None = $REGOLAB_RUN_DIR or the newest live run) for the service."""

    def __init__(
        self,
        where=None,
        service: str = "lander_camera/render",
        server_key: str | None = None,
        keys: str | None = None,
    ):
        self._next = 1
        self.socket = self.client = None
        if isinstance(where, str) and where.startswith(("tcp://", "ipc://")):
            import zmq

            from nodes.runtime.transport import _client_curve, context

            self.socket = context().socket(zmq.REQ)
            self.socket.linger = 0
            if server_key is not None or keys is not None:
                if keys is None:
                    raise ValueError("CURVE needs keys, the folder of the client's key pair")
                _client_curve(self.socket, Path(keys), server_key)
            self.socket.connect(where)
            self.endpoint = where
        else:
            from nodes.runtime.registry import resolve_run_dir
            from nodes.runtime.services import ServiceClient

            self.client = ServiceClient(
                resolve_run_dir(where, discover=True), service, "hil-client"
            )

    def call(self, body: dict, timeout: float = 10.0) -> dict:
        """One request body (PROTOCOL.md) -> the reply map; an error reply raises
        ``nodes.runtime.ServiceError`` with its text."""
        from nodes.runtime.services import ServiceError

        if self.client is not None:
            return self.client.call(body, timeout)
        import msgpack

        assert self.socket is not None  # either the service client or the socket
        self.socket.send(msgpack.packb(body, use_bin_type=True))
        if not self.socket.poll(int(timeout * 1000)):
            self.socket.close(0)
            raise ServiceError(f"{self.endpoint} did not answer within {timeout} s")
        rep = msgpack.unpackb(self.socket.recv(copy=False).buffer, raw=False)
        if not rep.get("ok"):
            raise ServiceError(f"{self.endpoint}: {rep.get('error')}")
        return rep

    def info(self, frame: str | None = None, timeout: float = 10.0) -> dict:
        """The tile set (``site``: the ground under the landing site, ``bounds_site_enu``),
        the frames and the camera and sun defaults."""
        body = {"op": "info"}
        if frame is not None:
            body["frame"] = frame
        return self.call(body, timeout)

    def request(
        self,
        t: float,
        R,
        C,
        timeout: float = 10.0,
        with_range: bool = True,
        frame: str | None = None,
        **extra,
    ) -> dict:
        """``frame``: "site_enu" or "moon_body_fixed" for R and C (and the reply's); None:
        the node's ``frame`` parameter. ``extra``: further request fields (sun, camera,
        exposure_s, layers)."""
        body = {
            "t": float(t),
            "request_id": self._next,
            "R": np.asarray(R, float).tolist(),
            "C": np.asarray(C, float).tolist(),
            "with_range": bool(with_range),
            **extra,
        }
        if frame is not None:
            body["frame"] = frame
        self._next += 1
        rep = self.call(body, timeout)
        rep["image"] = unpack_array(rep["image"])
        if "range" in rep:
            rep["range"] = unpack_array(rep["range"])
        if "layers" in rep:
            rep["layers"] = {k: unpack_array(v) for k, v in rep["layers"].items()}
        return rep

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
        if self.socket is not None:
            self.socket.close(0)
