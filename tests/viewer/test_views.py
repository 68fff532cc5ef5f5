"""The viewer messages of nodes.viewer.views, decoded with the schemas they carry (no
foxglove classes on the reading side): poses, images, calibrations, grids."""

from __future__ import annotations

import base64
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from messages.codec import Header, Message
from nodes.lib.calibration import CameraModel, Rig, project
from nodes.viewer.views import downscale, live_channels, scaled_K, schema_data, views

from .foxglove_client import protobuf_class


def decode(view):
    if view.encoding == "json":
        return json.loads(view.data)
    enc, data = schema_data(view.schema, view.encoding)
    assert enc == "protobuf"
    return protobuf_class(view.schema, base64.b64encode(data).decode()).FromString(view.data)


def pose_of(t):
    """(R parent->child, C) of a decoded FrameTransform."""
    q = t.rotation
    axes = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    return axes.T, np.array([t.translation.x, t.translation.y, t.translation.z])


def frame_message(rng, x_axis=0.75):
    R = Rotation.from_euler("xyz", [178.0, 3.0, -20.0], degrees=True).as_matrix()
    C_beam = np.array([0.1, -0.2, 1.3])
    K = np.array([[1600.0, 0, 650.0], [0, 1601.0, 500.0], [0, 0, 1]])
    cam = CameraModel("cam2", 640, 480, K, np.array([-0.09, 0.04, 0.0, 0.0, 0.0]), R, C_beam)
    gray = rng.integers(0, 255, (240, 320), dtype=np.uint8)
    bayer = rng.integers(0, 255, (480, 640), dtype=np.uint8)
    h = Header("camera_frame", 1, 7, 0, None, "camera", "4/cam2")
    f = dict(
        frame_id="4/cam2",
        station=4,
        camera="cam2",
        exposure_us=900.0,
        gain=1.0,
        x_axis=x_axis,
        stamp_ns=5,
    )
    Rn, Cn = cam.nominal_pose(x_axis)
    return Message(h, f, dict(gray=gray, bayer=bayer, R=Rn, C=Cn)), Rig([cam])


def test_frame_views_give_the_frame_tree_images_and_calibrations():
    msg, rig = frame_message(np.random.default_rng(1))
    got = {v.topic: decode(v) for v in views(msg, "camera/frames", 1_700_000_000_123_456_789, rig)}
    assert set(got) == {
        "/tf",
        "/camera/cam2/gray",
        "/camera/cam2/gray/calibration",
        "/camera/cam2/bayer",
        "/camera/cam2/bayer/calibration",
    }
    tf = {(t.parent_frame_id, t.child_frame_id): t for t in got["/tf"].transforms}
    assert set(tf) == {("bin", "beam"), ("beam", "cam2")}
    # bin -> beam -> cam2 composed is the frame's pose
    Rb, Cb = pose_of(tf["bin", "beam"])
    Rc, Cc = pose_of(tf["beam", "cam2"])
    R = Rc @ Rb
    C = Cb + Rb.T @ Cc
    assert np.allclose(R, msg.arrays["R"], atol=1e-12) and np.allclose(
        C, msg.arrays["C"], atol=1e-12
    )
    img = got["/camera/cam2/gray"]
    assert (img.width, img.height, img.encoding, img.step) == (320, 240, "mono8", 320)
    assert np.array_equal(np.frombuffer(img.data, np.uint8).reshape(240, 320), msg.arrays["gray"])
    assert img.timestamp.seconds == 1_700_000_000 and img.timestamp.nanos == 123_456_789
    assert got["/camera/cam2/bayer"].encoding == "bayer_rggb8"
    cal = got["/camera/cam2/gray/calibration"]
    assert (cal.width, cal.height, cal.frame_id) == (320, 240, "cam2")
    assert np.allclose(np.reshape(cal.K, (3, 3)), rig.camera("cam2").half().K)
    assert np.allclose(
        np.reshape(got["/camera/cam2/bayer/calibration"].K, (3, 3)), rig.camera("cam2").K
    )


def test_the_channels_made_before_any_client_are_those_of_the_live_views_of_a_frame():
    # the viewer makes these before its server starts (a channel made later can be refused
    # to a connected client); a live view of a frame on another channel would be made late
    msg, rig = frame_message(np.random.default_rng(2))
    live = views(msg, "camera/frames", 1, rig, max_px=200, bayer=False)
    assert {(v.topic, v.schema, v.encoding) for v in live} == set(live_channels(rig.names))
    assert live_channels([]) == [("/tf", "foxglove.FrameTransforms", "protobuf")]


def test_a_shrunk_image_keeps_its_calibration_true():
    """A bin point projects to the same place of the shrunk image with the scaled K."""
    msg, rig = frame_message(np.random.default_rng(2))
    vs = {v.topic: decode(v) for v in views(msg, "camera/frames", 0, rig, max_px=100, bayer=False)}
    img, cal = vs["/camera/cam2/gray"], vs["/camera/cam2/gray/calibration"]
    assert max(img.width, img.height) == 100 and "/camera/cam2/bayer" not in vs
    half = rig.camera("cam2").half()
    X = np.array([[0.8, -0.1, 0.05], [0.6, -0.3, -0.02]])
    uv = project(half.K, half.dist, msg.arrays["R"], msg.arrays["C"], X)
    uv_small = project(np.reshape(cal.K, (3, 3)), half.dist, msg.arrays["R"], msg.arrays["C"], X)
    s = img.width / 320
    assert np.allclose((uv + 0.5) * s - 0.5, uv_small, atol=1e-9)
    small, s2 = downscale(msg.arrays["gray"], 100)
    assert small.shape == (75, 100) and s2 == pytest.approx(100 / 320)
    assert abs(float(small.mean()) - float(msg.arrays["gray"].mean())) < 1.0  # area mean
    assert np.allclose(scaled_K(half.K, 1.0), half.K)


def test_a_dem_becomes_a_grid_with_its_south_row_first():
    h = np.arange(12, dtype=np.float32).reshape(3, 4)  # row 0 = north
    msg = Message(
        Header("dem_update", 1, 0, 0, None, "fusion", ""),
        dict(
            pass_id="preview",
            n_fused=3,
            n_expected=9,
            x0=1.0,
            y0=2.0,
            resolution=0.012,
            path="x.tif",
            final=False,
        ),
        dict(height=h),
    )
    got = {v.topic: decode(v) for v in views(msg, "fusion/dem", 0)}
    g = got["/fusion/dem/preview"]
    assert got["/fusion/dem/dem_update"]["n_fused"] == 3
    data = np.frombuffer(g.data, np.float32).reshape(3, 4)
    assert np.array_equal(data[0], h[2]) and g.column_count == 4 and g.row_stride == 16
    assert g.pose.position.x == 1.0 and g.pose.position.y == pytest.approx(2.0 - 3 * 0.012)
    assert g.cell_size.x == pytest.approx(0.012) and g.fields[0].name == "height"


def test_events_are_json_with_a_schema_that_names_their_fields():
    msg = Message(
        Header("scan_event", 1, 0, 0, None, "motion", ""),
        dict(event="done", station=4, n_stations=5, detail=""),
        {},
    )
    (v,) = views(msg, "motion/events", 0)
    assert (v.topic, v.schema, v.encoding) == (
        "/motion/events/scan_event",
        "regolab.scan_event",
        "json",
    )
    enc, schema = schema_data(v.schema, v.encoding)
    schema = json.loads(schema)
    assert enc == "jsonschema" and set(schema["required"]) == set(decode(v))
    assert schema["properties"]["station"]["type"] == "integer"


def test_the_mosaic_encoding_follows_the_cameras_bayer_cell():
    from nodes.viewer.views import ViewError, mosaic_encoding

    assert mosaic_encoding(None, np.uint8) == "bayer_rggb8"  # the simulated cameras
    assert mosaic_encoding("GBRG", np.uint8) == "bayer_gbrg8"
    assert mosaic_encoding("", np.uint8) == "mono8"  # a gray camera
    assert mosaic_encoding("BGGR", np.uint16) == "mono16"
    with pytest.raises(ViewError, match="XYZW"):
        mosaic_encoding("XYZW", np.uint8)
    msg, rig = frame_message(np.random.default_rng(4))
    msg.fields["bayer_pattern"] = "GRBG"
    got = {v.topic: decode(v) for v in views(msg, "camera/frames", 0, rig)}
    assert got["/camera/cam2/bayer"].encoding == "bayer_grbg8"


def test_a_full_resolution_frame_gets_the_full_cameras_calibration_and_an_odd_size_none():
    msg, rig = frame_message(np.random.default_rng(3))
    cam = rig.camera("cam2")
    msg.arrays["gray"] = np.zeros((480, 640), np.uint8)  # resolution = "full"
    got = {v.topic: decode(v) for v in views(msg, "camera/frames", 0, rig, max_px=640)}
    cal = got["/camera/cam2/gray/calibration"]
    assert (cal.width, cal.height) == (640, 480)
    assert np.allclose(np.reshape(cal.K, (3, 3)), cam.K)
    msg.arrays["gray"] = np.zeros((100, 640), np.uint8)  # neither full nor half: no calibration
    got = {v.topic for v in views(msg, "camera/frames", 0, rig, max_px=640)}
    assert "/camera/cam2/gray" in got and "/camera/cam2/gray/calibration" not in got
