"""The message types of the regolab chain: one table, one row per type.

Each row gives the schema version, the scalar fields (name -> python type) and the
array fields (name -> (dtype, ndim)). Arrays travel as their own zero-copy ZeroMQ frames;
everything else travels in the msgpack header. Frames, units and conventions:

- poses: ``R`` is the 3x3 rotation from the bin frame (or lunar frame for the lander) to
  the camera (OpenCV axes: x right, y down, z forward), ``C`` the camera centre in metres;
- ``frame_id`` of a camera frame is ``"<station>/<camera>"``, e.g. ``"3/cam1"``;
- images at half resolution are gray ``uint8``; raw Bayer is RGGB ``uint8`` or ``uint16``;
- depths are metres along the camera z axis, ``float32``, NaN where invalid;
- heights are metres, ``float32``, NaN for nodata.

Bump a type's version whenever its fields change: decoders refuse other versions.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class Schema:
    version: int
    fields: dict[str, type | tuple[type, ...]]
    arrays: dict[str, tuple[str | tuple[str, ...], int]] = field(default_factory=dict)
    optional: frozenset[str] = frozenset()  # arrays or fields that may be absent (None)


NUM = (int, float)
POSE_ARRAYS = {"R": ("float64", 2), "C": ("float64", 1)}

SCHEMAS: dict[str, Schema] = {
    # motion
    # every axis in one message: on a latest topic a message per axis would leave a slow
    # subscriber mostly the last axis's. Each of ``axes``: {"axis": str, "position": m,
    # "velocity": m/s, "statusword": int, "state": str (CiA 402), "target_reached": bool,
    # "fault": bool, "error_code": int (CiA 301 EMCY), "error_text": str}
    "axis_state": Schema(
        2,
        {
            "axes": list,
            "target": NUM,  # m, the beam's set-point (0 without one)
            "skew": NUM,  # m, the largest axis position less the smallest (0 before homing)
        },
    ),
    "station_halted": Schema(
        1,
        {
            "station": int,
            "n_stations": int,
            "x_plan": NUM,
            "x_measured": list,  # per axis, m
            "pass_id": str,
        },
    ),
    "scan_event": Schema(
        1,
        {
            # event: started | station_captured | done | fault | reset | resumed
            "event": str,
            "station": int,
            "n_stations": int,
            "detail": str,
        },
    ),
    "motion_fault": Schema(
        1,
        {
            "axis": str,
            "error_code": int,
            "error_text": str,
            "source": str,
            "station": int,
        },
    ),
    # an emergency stop: both axes quick-stopped from any state, a reset needed
    "estop": Schema(1, {"reason": str}),
    # camera
    "camera_frame": Schema(
        1,
        {
            "frame_id": str,
            "station": int,
            "camera": str,
            "exposure_us": NUM,
            "gain": NUM,
            "x_axis": NUM,
            "stamp_ns": int,
            # from a real camera (genicam backend): its serial, PixelFormat, Bayer cell of the
            # raw image ("" = gray camera), host time of the trigger, the device's frame id and
            # timestamp (ns); absent from simulated frames
            "serial": str,
            "pixel_format": str,
            "bayer_pattern": str,
            "trigger_ns": int,
            "device_frame_id": int,
            "device_stamp_ns": int,
        },
        {
            "gray": ("uint8", 2),  # half resolution
            "bayer": (
                ("uint8", "uint16"),
                2,
            ),  # full resolution raw: RGGB unless bayer_pattern says
            **POSE_ARRAYS,  # nominal pose from axis position + calibration
        },
        optional=frozenset(
            {
                "bayer",
                "serial",
                "pixel_format",
                "bayer_pattern",
                "trigger_ns",
                "device_frame_id",
                "device_stamp_ns",
            }
        ),
    ),
    # orientation
    "camera_pose": Schema(
        1,
        {
            "frame_id": str,
            "station": int,
            "camera": str,
            "quality": str,  # preview | refined
            "reprojection_rms_px": NUM,
            "n_points": int,
            "oriented": bool,
        },
        {**POSE_ARRAYS, "covariance": ("float64", 2)},
    ),  # 6x6: rotation vector (rad), centre (m)
    "poses_complete": Schema(1, {"quality": str, "n_frames": int, "path": str}),
    # stereo
    "stereo_pair": Schema(
        1,
        {
            "pair_id": str,
            "pass_id": str,
            "left_id": str,
            "right_id": str,
            "camera": str,
            "attempt": int,
        },
        {
            "left": ("uint8", 2),
            "right": ("uint8", 2),
            "R_left": ("float64", 2),
            "C_left": ("float64", 1),
            "R_right": ("float64", 2),
            "C_right": ("float64", 1),
            "K": ("float64", 2),
            "dist": ("float64", 1),  # half-resolution camera model
        },
    ),
    "depth_map": Schema(
        1,
        {
            "pair_id": str,
            "pass_id": str,
            "frame_id": str,
            "camera": str,
            "min_disparity": NUM,
            "n_disparities": int,
            "valid_fraction": NUM,
            "compute_s": NUM,
            "right_id": str,
        },
        {
            "depth": ("float32", 2),
            "valid": ("bool", 2),
            **POSE_ARRAYS,
            "K": ("float64", 2),  # of the rectified left image, like R and C
            "dist": ("float64", 1),
            # the pair's frames as matched, with their camera model and poses (the
            # stereo_pair arrays): the fusion node refines its final DEM on them
            "left": ("uint8", 2),
            "right": ("uint8", 2),
            "frame_K": ("float64", 2),
            "frame_dist": ("float64", 1),
            "R_left": ("float64", 2),
            "C_left": ("float64", 1),
            "R_right": ("float64", 2),
            "C_right": ("float64", 1),
        },
        optional=frozenset(
            {"right_id", "left", "right", "frame_K", "frame_dist"}
            | {"R_left", "C_left", "R_right", "C_right"}
        ),
    ),
    "pass_complete": Schema(1, {"pass_id": str, "n_items": int, "what": str}),
    # an item a stage could not do: ``retry`` False when another attempt would fail the same
    # way (bad input), ``final`` True when the stage gives it up (nodes/lib/failures.py)
    "work_failed": Schema(
        1,
        {
            "stage": str,
            "pass_id": str,
            "item": str,
            "reason": str,
            "retry": bool,
            "attempts": int,
            "final": bool,
        },
    ),
    # fusion
    "dem_update": Schema(
        1,
        {
            "pass_id": str,
            "n_fused": int,
            "n_expected": int,
            "x0": NUM,
            "y0": NUM,
            "resolution": NUM,
            "path": str,
            "final": bool,
        },
        {"height": ("float32", 2)},
        optional=frozenset({"height"}),
    ),
    "tiles_ready": Schema(1, {"index_path": str, "n_tiles": int}),
    # lander camera
    "lander_image": Schema(
        1,
        {
            "t": NUM,
            "request_id": int,
            "altitude_m": NUM,
            "render_s": NUM,
        },
        {"image": ("uint16", 2), "range": ("float32", 2), **POSE_ARRAYS},
    ),
    # runtime: request/reply of node.service / node.call: ``body`` is the service's own dict
    "service_request": Schema(1, {"service": str, "request_id": int, "body": dict}),
    "service_reply": Schema(
        1,
        {
            "service": str,
            "request_id": int,
            "ok": bool,
            "error": str,
            "body": dict,
        },
    ),
}


def register(name: str, schema: Schema) -> None:
    """Add a message type at run time (tests, plug-ins). Re-registering the same schema is a
    no-op; a different schema under an existing name is refused."""
    old = SCHEMAS.get(name)
    if old is not None and old != schema:
        raise ValueError(f"message type {name!r} already registered with another schema")
    SCHEMAS[name] = schema
