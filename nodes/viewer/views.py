"""regolab messages as messages every viewer decodes: Foxglove's well-known schemas in
protobuf (``foxglove_schemas_protobuf``) and, for the rest, JSON with a JSON schema.

One function, ``views(msg, stamp_ns, rig, max_px)``, turns a regolab ``Message`` into a list
of ``View`` (viewer topic, schema, bytes). The records (``nodes.runtime.record``) write them
as MCAP channels beside the raw ones; the live viewer (``nodes.viewer``) serves them over
Foxglove's WebSocket protocol. Viewer topics, by regolab message:

- camera_frame: ``/camera/<cam>/gray``, ``/camera/<cam>/bayer``: foxglove.RawImage (mono8/16;
  the mosaic ``bayer_<bayer_pattern>8``, RGGB by default; 16-bit as mono16); ``/tf``:
  foxglove.FrameTransforms ``bin`` -> ``beam`` (axis position), ``beam`` -> ``<cam>``; with a
  rig, ``/camera/<cam>/gray/calibration``, ``.../bayer/calibration``:
  foxglove.CameraCalibration.
- axis_state: ``/tf`` (and JSON): foxglove.FrameTransforms ``bin`` -> ``beam`` (the beam
  moving: the mean of its axes' positions).
- camera_pose: ``/tf``: foxglove.FrameTransforms ``bin`` -> ``<quality>/<station>_<cam>``.
- dem_update: ``/fusion/dem/<pass_id>``: foxglove.Grid (float32 ``height``, m, in ``bin``).
- lander_image: ``/lander/image``: foxglove.RawImage mono16; ``/tf``: ``<pose frame>`` ->
  ``lander_camera``.
- every other type: ``/<topic>/<type>``: JSON of its fields (arrays left out), JSON schema
  ``regolab.<type>`` from ``messages.types``.

Frames follow Foxglove's conventions: a ``FrameTransform`` gives the child's pose in the
parent (translation = the child's origin in parent coordinates, rotation = its axes), and
camera frames are OpenCV's optical axes (x right, y down, z forward), which Foxglove's
``CameraCalibration`` assumes too.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cache
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from messages.types import SCHEMAS

if TYPE_CHECKING:
    from nodes.lib.calibration import Rig

PROTOBUF = "protobuf"
JSON = "json"
TF_TOPIC = "/tf"
BIN, BEAM, LANDER = "bin", "beam", "lander_camera"
JSON_PREFIX = "regolab."  # JSON schema names: regolab.<message type>


@dataclass(frozen=True)
class View:
    """One viewer message: ``topic``, ``schema`` (a protobuf full name such as
    ``foxglove.RawImage``, or a regolab type for JSON), ``encoding`` (``protobuf`` | ``json``)
    and the serialized ``data``; ``key`` tells views of one topic apart that are not newer
    versions of each other (on ``/tf``: the child frames)."""

    topic: str
    schema: str
    encoding: str
    data: bytes
    key: str = ""


class ViewError(ValueError):
    """A message cannot be shown: the text names the message and what is wrong."""


# --- schemas ---------------------------------------------------------------------------------


def _pb():
    # imported on first use: a node that never shows anything does not pay for protobuf
    from foxglove_schemas_protobuf import (
        CameraCalibration_pb2,
        FrameTransforms_pb2,
        Grid_pb2,
        PackedElementField_pb2,
        RawImage_pb2,
    )

    return {
        "foxglove.RawImage": RawImage_pb2.RawImage,
        "foxglove.CameraCalibration": CameraCalibration_pb2.CameraCalibration,
        "foxglove.FrameTransforms": FrameTransforms_pb2.FrameTransforms,
        "foxglove.Grid": Grid_pb2.Grid,
        "foxglove.PackedElementField": PackedElementField_pb2.PackedElementField,
    }


@cache
def schema_data(name: str, encoding: str) -> tuple[str, bytes]:
    """(schema encoding, schema bytes) of a view schema: a protobuf FileDescriptorSet with
    every dependency (what MCAP and the WebSocket protocol carry), or a JSON schema."""
    if encoding == PROTOBUF:
        from mcap_protobuf.schema import build_file_descriptor_set

        return "protobuf", build_file_descriptor_set(_pb()[name]).SerializeToString()
    if encoding == JSON:
        return "jsonschema", json.dumps(json_schema(name)).encode()
    raise ViewError(f"unknown view encoding {encoding!r} (protobuf, json)")


_JSON_TYPES = {
    str: "string",
    int: "integer",
    float: "number",
    bool: "boolean",
    list: "array",
    dict: "object",
}


def json_schema(mtype: str) -> dict:
    """The JSON schema of a regolab type's fields (``messages.types.SCHEMAS``); ``mtype``
    with or without the ``regolab.`` prefix."""
    mtype = mtype.removeprefix(JSON_PREFIX)
    s = SCHEMAS.get(mtype)
    if s is None:
        raise ViewError(f"no message type {mtype!r} in messages.types")
    props = {}
    for name, t in s.fields.items():
        ts = t if isinstance(t, tuple) else (t,)
        kinds = sorted({_JSON_TYPES.get(x, "string") for x in ts})
        props[name] = {"type": kinds[0] if len(kinds) == 1 else kinds}
    return {
        "title": mtype,
        "type": "object",
        "properties": props,
        "required": sorted(n for n in s.fields if n not in s.optional),
    }


# --- pure helpers ----------------------------------------------------------------------------


def quaternion(R: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of the rotation matrix ``R`` (3x3, proper)."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = (float(v) for v in Rotation.from_matrix(np.asarray(R, np.float64)).as_quat())
    return x, y, z, w


def downscale(img: np.ndarray, max_px: int) -> tuple[np.ndarray, float]:
    """``img`` (H, W) shrunk by area averaging so that its longer side is at most ``max_px``
    (0: unchanged); returns (image, scale factor new/old)."""
    h, w = img.shape[:2]
    if max_px <= 0 or max(h, w) <= max_px:
        return img, 1.0
    import cv2

    s = max_px / max(h, w)
    size = (max(1, round(w * s)), max(1, round(h * s)))
    out = cv2.resize(np.ascontiguousarray(img), size, interpolation=cv2.INTER_AREA)
    return out, size[0] / w


def scaled_K(K: np.ndarray, s: float) -> np.ndarray:
    """The pinhole ``K`` (3x3, pixels, centres at integers) of the image resampled by ``s``."""
    K = np.array(K, np.float64)
    K[0, 0] *= s
    K[1, 1] *= s
    K[0, 2] = (K[0, 2] + 0.5) * s - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * s - 0.5
    return K


def _stamp(m, ns: int):
    m.timestamp.FromNanoseconds(int(ns))
    return m


def raw_image(img: np.ndarray, frame_id: str, stamp_ns: int, encoding: str | None = None):
    """A ``foxglove.RawImage`` of ``img`` (H, W) uint8 or uint16; ``encoding`` defaults to
    mono8 / mono16 by dtype."""
    img = np.ascontiguousarray(img)
    if img.ndim != 2 or img.dtype not in (np.uint8, np.uint16):
        raise ViewError(
            f"{frame_id}: an image must be 2-D uint8 or uint16, got {img.dtype} {img.shape}"
        )
    if encoding is None:
        encoding = "mono8" if img.dtype == np.uint8 else "mono16"
    m = _pb()["foxglove.RawImage"](
        frame_id=frame_id,
        width=img.shape[1],
        height=img.shape[0],
        encoding=encoding,
        step=img.strides[0],
        data=img.tobytes(),
    )
    return _stamp(m, stamp_ns)


def camera_calibration(
    K: np.ndarray, dist: np.ndarray, width: int, height: int, frame_id: str, stamp_ns: int
):
    """A ``foxglove.CameraCalibration`` (plumb_bob = OpenCV's k1 k2 p1 p2 k3) of a camera."""
    K = np.asarray(K, np.float64)
    P = np.zeros((3, 4))
    P[:, :3] = K
    m = _pb()["foxglove.CameraCalibration"](
        frame_id=frame_id,
        width=int(width),
        height=int(height),
        distortion_model="plumb_bob",
        D=[float(v) for v in np.asarray(dist).ravel()],
        K=K.ravel().tolist(),
        R=np.eye(3).ravel().tolist(),
        P=P.ravel().tolist(),
    )
    return _stamp(m, stamp_ns)


def transforms(items: list[tuple[str, str, npt.ArrayLike, npt.ArrayLike]], stamp_ns: int):
    """``foxglove.FrameTransforms`` of (parent, child, R parent->child, C child origin in the
    parent, m): regolab's poses (R rotates parent vectors into the child, C its centre)."""
    ft = _pb()["foxglove.FrameTransforms"]()
    for parent, child, R, C in items:
        t = ft.transforms.add(parent_frame_id=parent, child_frame_id=child)
        _stamp(t, stamp_ns)
        C = np.asarray(C, np.float64).ravel()
        t.translation.x, t.translation.y, t.translation.z = (float(v) for v in C)
        # the child's axes in the parent: the transpose of parent -> child
        q = quaternion(np.asarray(R, np.float64).T)
        t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w = q
    return ft


def height_grid(
    height: np.ndarray, x0: float, y_top: float, res: float, frame_id: str, stamp_ns: int
):
    """A ``foxglove.Grid`` of a north-up height raster (rows, cols) float32 m whose top-left
    corner is (x0, y_top), cells ``res`` m: row 0 of the grid is the southern row, as
    Foxglove lays rows along +y."""
    h = np.ascontiguousarray(np.flipud(np.asarray(height, np.float32)))
    rows, cols = h.shape
    pb = _pb()
    F = pb["foxglove.PackedElementField"]
    g = pb["foxglove.Grid"](
        frame_id=frame_id, column_count=cols, row_stride=cols * 4, cell_stride=4, data=h.tobytes()
    )
    g.cell_size.x = g.cell_size.y = float(res)
    g.pose.position.x, g.pose.position.y = float(x0), float(y_top) - rows * float(res)
    g.pose.orientation.w = 1.0
    g.fields.add(name="height", offset=0, type=F.NumericType.FLOAT32)
    return _stamp(g, stamp_ns)


def json_view(topic: str, mtype: str, fields: dict) -> View:
    return View(
        f"/{topic.strip('/')}/{mtype}",
        JSON_PREFIX + mtype,
        JSON,
        json.dumps(fields, default=_jsonable, separators=(",", ":")).encode(),
    )


def _jsonable(v):
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (bytes, memoryview)):
        return bytes(v).hex()
    raise TypeError(f"{type(v).__name__} is not JSON")


# --- a message's views -----------------------------------------------------------------------


def _at(topic: str, name: str, m) -> View:
    key = (
        ",".join(t.child_frame_id for t in m.transforms)
        if name == "foxglove.FrameTransforms"
        else ""
    )
    return View(topic, name, PROTOBUF, m.SerializeToString(), key)


def views(
    msg, topic: str, stamp_ns: int, rig=None, max_px: int = 0, bayer: bool = True
) -> list[View]:
    """The views of the regolab message ``msg`` received on ``topic`` at ``stamp_ns`` (ns
    since the epoch): see the module's table. ``rig`` (``nodes.lib.calibration.Rig``) adds the
    camera calibrations; ``max_px`` > 0 shrinks images to that longer side (the live view);
    ``bayer`` false leaves the full-resolution mosaic out."""
    f, a, t = msg.fields, msg.arrays, msg.type
    if t == "camera_frame":
        return _frame_views(f, a, stamp_ns, rig, max_px, bayer)
    if t == "axis_state":
        x = float(np.mean([a["position"] for a in f["axes"]])) if f["axes"] else 0.0
        return [
            _at(
                TF_TOPIC,
                "foxglove.FrameTransforms",
                transforms([(BIN, BEAM, np.eye(3), (x, 0.0, 0.0))], stamp_ns),
            ),
            json_view(topic, t, f),
        ]
    if t == "camera_pose":
        child = f"{f['quality']}/{f['station']}_{f['camera']}"
        return [
            _at(
                TF_TOPIC,
                "foxglove.FrameTransforms",
                transforms([(BIN, child, a["R"], a["C"])], stamp_ns),
            ),
            json_view(topic, t, f),
        ]
    if t == "dem_update":
        out = [json_view(topic, t, f)]
        if a.get("height") is not None:
            out.append(
                _at(
                    f"/fusion/dem/{f['pass_id']}",
                    "foxglove.Grid",
                    height_grid(a["height"], f["x0"], f["y0"], f["resolution"], BIN, stamp_ns),
                )
            )
        return out
    if t == "lander_image":
        img, s = downscale(a["image"], max_px)
        parent = msg.header.frame_id or "site_enu"
        return [
            _at("/lander/image", "foxglove.RawImage", raw_image(img, LANDER, stamp_ns, "mono16")),
            _at(
                TF_TOPIC,
                "foxglove.FrameTransforms",
                transforms([(parent, LANDER, a["R"], a["C"])], stamp_ns),
            ),
            json_view(topic, t, f),
        ]
    return [json_view(topic, t, f)]


BAYER = {"RGGB", "BGGR", "GBRG", "GRBG"}


def mosaic_encoding(pattern: str | None, dtype) -> str:
    """The RawImage encoding of a raw image: ``bayer_<cell>8`` for 8-bit mosaics (RGGB
    unless ``pattern`` says otherwise; "" = a gray camera: mono8), 16-bit ones as mono16
    (Foxglove's Bayer encodings are 8-bit)."""
    if np.dtype(dtype) != np.uint8:
        return "mono16"
    cell = "RGGB" if pattern is None else str(pattern).upper()
    if cell == "":
        return "mono8"
    if cell not in BAYER:
        raise ViewError(f"unknown Bayer pattern {pattern!r} (one of {sorted(BAYER)} or '')")
    return f"bayer_{cell.lower()}8"


def camera_topic(cam: str, kind: str) -> str:
    """The viewer topic of camera ``cam``'s ``kind`` image (``gray``, ``bayer``)."""
    return f"/camera/{cam}/{kind}"


def calibration_topic(cam: str, kind: str) -> str:
    """The viewer topic of the calibration that goes with ``camera_topic(cam, kind)``."""
    return f"{camera_topic(cam, kind)}/calibration"


def live_channels(cameras: list[str]) -> list[tuple[str, str, str]]:
    """(topic, schema, encoding) of the frame tree and of the live views of ``cameras``' frames
    (``views`` with ``bayer`` false and a rig): the channels a viewer can make before a client
    connects."""
    out = [(TF_TOPIC, "foxglove.FrameTransforms", PROTOBUF)]
    for cam in cameras:
        out.append((camera_topic(cam, "gray"), "foxglove.RawImage", PROTOBUF))
        out.append((calibration_topic(cam, "gray"), "foxglove.CameraCalibration", PROTOBUF))
    return out


def _frame_views(f: dict, a: dict, stamp_ns: int, rig, max_px: int, bayer: bool) -> list[View]:
    cam = f["camera"]
    x = float(f["x_axis"])
    # the beam frame is the bin frame shifted along x by the axis position
    # (nodes/lib/calibration.py)
    R, C = np.asarray(a["R"]), np.asarray(a["C"], np.float64) - (x, 0.0, 0.0)
    out = [
        _at(
            TF_TOPIC,
            "foxglove.FrameTransforms",
            transforms([(BIN, BEAM, np.eye(3), (x, 0.0, 0.0)), (BEAM, cam, R, C)], stamp_ns),
        )
    ]
    gray, s = downscale(a["gray"], max_px)
    out.append(_at(camera_topic(cam, "gray"), "foxglove.RawImage", raw_image(gray, cam, stamp_ns)))
    model = None
    if rig is not None:
        try:
            model = rig.camera(cam)
        except ValueError:
            model = None
    try:
        gm = model.for_image(a["gray"].shape) if model is not None else None  # half or full
    except ValueError:  # not this camera's image size: shown without its calibration
        gm = None
    if gm is not None:
        out.append(
            _at(
                calibration_topic(cam, "gray"),
                "foxglove.CameraCalibration",
                camera_calibration(
                    scaled_K(gm.K, s), gm.dist, gray.shape[1], gray.shape[0], cam, stamp_ns
                ),
            )
        )
    mosaic = a.get("bayer")
    if bayer and mosaic is not None:
        enc = mosaic_encoding(f.get("bayer_pattern"), mosaic.dtype)
        out.append(
            _at(
                camera_topic(cam, "bayer"),
                "foxglove.RawImage",
                raw_image(mosaic, cam, stamp_ns, enc),
            )
        )
        if model is not None:
            out.append(
                _at(
                    calibration_topic(cam, "bayer"),
                    "foxglove.CameraCalibration",
                    camera_calibration(
                        model.K, model.dist, mosaic.shape[1], mosaic.shape[0], cam, stamp_ns
                    ),
                )
            )
    return out


class RecordViews:
    """The view channels of a record (``nodes.runtime.record`` with ``views =
    "nodes.viewer.views"``): ``of`` gives a message's views, ``schema_data`` their schemas.
    ``options["calibration"]`` (the rig's file) adds the camera calibrations; it is read at
    the first camera frame, once a launch file's testbed has written it. A message that
    cannot be shown is logged once per type and recorded raw only (a view never stops a
    record)."""

    schema_data = staticmethod(schema_data)

    def __init__(self, options: dict, log):
        unknown = set(options) - {"calibration"}
        if unknown:
            raise ValueError(f"view_options: unknown {', '.join(sorted(unknown))} (calibration)")
        self.calibration, self.log = str(options.get("calibration", "")), log
        self.rig: Rig | None = None
        self.failed: set[str] = set()

    def of(self, msg, topic: str, now_ns: int) -> list[View]:
        if msg.type == "camera_frame" and self.rig is None and self.calibration:
            from nodes.lib.calibration import CalibrationError, load_calibration

            try:
                self.rig = load_calibration(self.calibration)
            except CalibrationError as e:
                self.log.warning("no camera calibrations in the view channels: %s", e)
                self.calibration = ""
        try:
            return views(msg, topic, now_ns, self.rig)
        except Exception as e:  # a bad array shape, a field of a newer version
            if msg.type not in self.failed:
                self.failed.add(msg.type)
                self.log.warning(
                    "no view channel for %s on %s: %s: %s", msg.type, topic, type(e).__name__, e
                )
            return []
