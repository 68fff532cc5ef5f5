"""Hardware-in-the-loop: pose requests in, the image for exactly that pose and time out.

Over the runtime's service API (nodes/README.md) the request body is the fields and arrays
of a ``lander_pose_command`` (``t``, ``request_id``, ``R`` 3x3 nested list, ``C`` 3 list;
optionally ``with_range``: false) and the reply body those of a ``lander_image``, arrays as
``{"dtype", "shape", "data": bytes}`` (``range`` left out when ``with_range`` is false).
The same frame is also published as a ``lander_image`` message on ``lander/images``.
"""
from __future__ import annotations

import numpy as np

from messages import encode

from .render import Frame, Renderer


class RequestError(ValueError):
    """A pose request does not match ``lander_pose_command``; the text says how."""


def parse_request(body: dict) -> tuple[float, int, np.ndarray, np.ndarray]:
    """(t, request_id, R, C) of a request body, checked against the message schema."""
    try:
        R = np.asarray(body["R"], dtype=np.float64)
        C = np.asarray(body["C"], dtype=np.float64)
        fields = {"t": body["t"], "request_id": body.get("request_id", 0)}
    except (KeyError, TypeError, ValueError) as e:
        raise RequestError(f"lander_pose_command needs t, R (3x3) and C (3): {e}") from None
    try:
        encode("lander_pose_command", fields, {"R": R, "C": C})
    except ValueError as e:
        raise RequestError(str(e)) from None
    if R.shape != (3, 3) or C.shape != (3,) or not (np.all(np.isfinite(R)) and np.all(np.isfinite(C))):
        raise RequestError(f"R must be 3x3 and C 3 finite numbers, got {R.shape} and {C.shape}")
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        raise RequestError("R is not a rotation matrix")
    return float(fields["t"]), int(fields["request_id"]), R, C


def pack_array(a: np.ndarray) -> dict:
    a = np.ascontiguousarray(a)
    return {"dtype": a.dtype.name, "shape": list(a.shape), "data": a.tobytes()}


def unpack_array(d: dict) -> np.ndarray:
    return np.frombuffer(d["data"], dtype=d["dtype"]).reshape(d["shape"])


def image_fields(f: Frame, request_id: int) -> tuple[dict, dict]:
    """(fields, arrays) of the ``lander_image`` message of a frame."""
    return ({"t": f.t, "request_id": int(request_id), "altitude_m": f.altitude_m,
             "render_s": f.render_s},
            {"image": f.image, "range": f.range, "R": f.R, "C": f.C})


def serve(renderer: Renderer, body: dict) -> tuple[dict, Frame, int]:
    """Render the pose of a request: (reply body, frame, request_id)."""
    t, rid, R, C = parse_request(body)
    f = renderer.render(R, C, t)
    fields, arrays = image_fields(f, rid)
    reply = dict(fields)
    reply["image"] = pack_array(arrays["image"])
    if body.get("with_range", True):          # 4 MB at 1024x1024: optional for speed
        reply["range"] = pack_array(arrays["range"])
    reply["R"] = f.R.tolist()
    reply["C"] = f.C.tolist()
    return reply, f, rid


class HilClient:
    """Client side: ``HilClient(run_dir).request(t, R, C)`` -> the reply with ``image``
    (uint16 HxW) and ``range`` (float32 HxW) as arrays; one connection for all requests."""

    def __init__(self, run_dir, service: str = "lander_camera/render"):
        from nodes.runtime.registry import resolve_run_dir
        from nodes.runtime.services import ServiceClient
        self.client = ServiceClient(resolve_run_dir(run_dir, discover=True), service, "hil-client")
        self._next = 1

    def request(self, t: float, R, C, timeout: float = 10.0, with_range: bool = True) -> dict:
        body = {"t": float(t), "request_id": self._next, "R": np.asarray(R, float).tolist(),
                "C": np.asarray(C, float).tolist(), "with_range": bool(with_range)}
        self._next += 1
        rep = self.client.call(body, timeout)
        rep["image"] = unpack_array(rep["image"])
        if "range" in rep:
            rep["range"] = unpack_array(rep["range"])
        return rep

    def close(self) -> None:
        self.client.close()
