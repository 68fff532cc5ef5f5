"""Hardware-in-the-loop: pose requests in, the image for exactly that pose and time out.

Over the runtime's service API (nodes/README.md) the request body is the fields and arrays
of a ``lander_pose_command`` (``t``, ``request_id``, ``R`` 3x3 nested list, ``C`` 3 list;
optionally ``with_range``: false, and ``frame``: "site_enu" or "moon_body_fixed", the
frame of R and C, default the node's ``frame`` parameter; see ``frames.py``) and the reply
body those of a ``lander_image``, arrays as ``{"dtype", "shape", "data": bytes}``
(``range`` left out when ``with_range`` is false), its ``R`` and ``C`` in the request's
frame, which ``frame`` names. The same frame is also published as a ``lander_image``
message on ``lander/images``, its header's ``frame_id`` naming the frame of its R and C.
"""
from __future__ import annotations

import numpy as np

from messages import encode

from .frames import SITE_ENU, FrameError, SiteFrame, check_frame
from .render import Frame, Renderer


class RequestError(ValueError):
    """A pose request does not match ``lander_pose_command``; the text says how."""


def parse_request(body: dict, default_frame: str = SITE_ENU) -> tuple[float, int, np.ndarray, np.ndarray, str]:
    """(t, request_id, R, C, frame) of a request body, checked against the message schema;
    R and C as given, in ``frame``."""
    try:
        R = np.asarray(body["R"], dtype=np.float64)
        C = np.asarray(body["C"], dtype=np.float64)
        fields = {"t": body["t"], "request_id": body.get("request_id", 0)}
    except (KeyError, TypeError, ValueError) as e:
        raise RequestError(f"lander_pose_command needs t, R (3x3) and C (3): {e}") from None
    frame = body.get("frame", default_frame)
    try:
        check_frame(frame)
    except FrameError as e:
        raise RequestError(str(e)) from None
    try:
        encode("lander_pose_command", fields, {"R": R, "C": C})
    except ValueError as e:
        raise RequestError(str(e)) from None
    if R.shape != (3, 3) or C.shape != (3,) or not (np.all(np.isfinite(R)) and np.all(np.isfinite(C))):
        raise RequestError(f"R must be 3x3 and C 3 finite numbers, got {R.shape} and {C.shape}")
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        raise RequestError("R is not a rotation matrix")
    return float(fields["t"]), int(fields["request_id"]), R, C, frame


def pack_array(a: np.ndarray) -> dict:
    """An array as a msgpack-able dict; ``data`` a view on the array (msgpack copies it
    once, straight into the message)."""
    a = np.ascontiguousarray(a)
    return {"dtype": a.dtype.name, "shape": list(a.shape), "data": memoryview(a).cast("B")}


def unpack_array(d: dict) -> np.ndarray:
    return np.frombuffer(d["data"], dtype=d["dtype"]).reshape(d["shape"])


def image_fields(f: Frame, request_id: int, frame: str = SITE_ENU,
                 site_frame: SiteFrame | None = None) -> tuple[dict, dict]:
    """(fields, arrays) of the ``lander_image`` message of a frame, its R and C in ``frame``
    (``site_frame`` converts them when that is not the scene's site_enu)."""
    R, C = f.R, f.C
    if frame != SITE_ENU:
        if site_frame is None:
            raise FrameError(f"poses in {frame} need the site's frame")
        R, C = site_frame.pose_to(frame, R, C)
    return ({"t": f.t, "request_id": int(request_id), "altitude_m": f.altitude_m,
             "render_s": f.render_s},
            {"image": f.image, "range": f.range, "R": R, "C": C})


def serve(renderer: Renderer, body: dict, default_frame: str = SITE_ENU) -> tuple[dict, Frame, int, str]:
    """Render the pose of a request: (reply body, frame, request_id, pose frame name)."""
    t, rid, R, C, frame = parse_request(body, default_frame)
    sf = None
    if frame != SITE_ENU:
        try:
            sf = renderer.scene.site_frame
        except FrameError as e:
            raise RequestError(f"frame {frame}: {e}") from None
        R, C = sf.pose_from(frame, R, C)
    f = renderer.render(R, C, t)
    fields, arrays = image_fields(f, rid, frame, sf)
    reply = dict(fields)
    reply["image"] = pack_array(arrays["image"])
    if body.get("with_range", True):          # 4 MB at 1024x1024: optional for speed
        reply["range"] = pack_array(arrays["range"])
    reply["R"] = arrays["R"].tolist()
    reply["C"] = arrays["C"].tolist()
    reply["frame"] = frame
    return reply, f, rid, frame


class HilClient:
    """Client side: ``HilClient(run_dir).request(t, R, C)`` -> the reply with ``image``
    (uint16 HxW) and ``range`` (float32 HxW) as arrays (read-only views on the reply);
    one connection for all requests."""

    def __init__(self, run_dir, service: str = "lander_camera/render"):
        from nodes.runtime.registry import resolve_run_dir
        from nodes.runtime.services import ServiceClient
        self.client = ServiceClient(resolve_run_dir(run_dir, discover=True), service, "hil-client")
        self._next = 1

    def request(self, t: float, R, C, timeout: float = 10.0, with_range: bool = True,
                frame: str | None = None) -> dict:
        """``frame``: "site_enu" or "moon_body_fixed" for R and C (and the reply's); None:
        the node's ``frame`` parameter."""
        body = {"t": float(t), "request_id": self._next, "R": np.asarray(R, float).tolist(),
                "C": np.asarray(C, float).tolist(), "with_range": bool(with_range)}
        if frame is not None:
            body["frame"] = frame
        self._next += 1
        rep = self.client.call(body, timeout)
        rep["image"] = unpack_array(rep["image"])
        if "range" in rep:
            rep["range"] = unpack_array(rep["range"])
        return rep

    def close(self) -> None:
        self.client.close()
