"""Poses in the Moon's body-fixed frame, checked against PROJ's own conversions."""

from __future__ import annotations

import json

import numpy as np
import pytest
from rasterio.crs import CRS
from rasterio.warp import transform

from nodes.lander_camera.camera import PinholeCamera, look_at
from nodes.lander_camera.descent import render_descent
from nodes.lander_camera.frames import (
    MOON_RADIUS_M,
    FrameError,
    body_fixed_to_latlon,
    latlon_to_body_fixed,
    site_frame,
)
from nodes.lander_camera.hil import RequestError, serve
from nodes.lander_camera.render import Renderer
from nodes.lander_camera.scene import Layer, build_scene
from nodes.lander_camera.testset import add_craters, resample, taper
from nodes.lander_camera.trajectory import descent
from nodes.lib.geotiff import Raster

POLAR = "IAU_2015:30135"  # south polar stereographic, Moon 2015 sphere
GEO = "IAU_2015:30100"
GEOCENT = CRS.from_proj4(f"+proj=geocent +R={MOON_RADIUS_M} +units=m +no_defs")
PAPER_SITE = (-89.4427, -137.3979)
# the LOLA Kepler file's CRS (orthographic on the 1737.4 km sphere), as the test tile set has it
KEPLER_WKT = (
    'PROJCS["unnamed",GEOGCS["unnamed ellipse",DATUM["unknown",SPHEROID["unnamed",'
    '1737400,0]],PRIMEM["Greenwich",0],UNIT["degree",0.0174532925199433]],'
    'PROJECTION["Orthographic"],PARAMETER["latitude_of_origin",8.12],'
    'PARAMETER["central_meridian",-38.01],PARAMETER["false_easting",0],'
    'PARAMETER["false_northing",0],UNIT["metre",1]]'
)


def proj_body_fixed(crs, x, y, h):
    """Body-fixed XYZ of CRS points with heights: PROJ unprojects, PROJ converts to geocentric."""
    from nodes.fusion.blend import geographic_crs

    lon, lat = transform(CRS.from_string(crs), geographic_crs(crs), list(x), list(y))
    X, Y, Z = transform(GEO, GEOCENT, lon, lat, list(h))
    return np.stack([X, Y, Z], 1), np.array(lat), np.array(lon)


def test_latlon_to_body_fixed_matches_proj():
    lat = np.array([0.0, 0.0, 45.0, -30.0, PAPER_SITE[0], 8.12, 90.0])
    lon = np.array([0.0, 90.0, -120.0, 170.0, PAPER_SITE[1], -38.01, 10.0])
    h = np.array([0.0, 10.0, -2500.0, 4000.0, 1250.0, -3000.0, 5.0])
    X, Y, Z = transform(GEO, GEOCENT, lon.tolist(), lat.tolist(), h.tolist())
    ours = latlon_to_body_fixed(lat, lon, h)
    assert np.abs(ours - np.stack([X, Y, Z], 1)).max() < 1e-6
    assert np.allclose(ours[0], [MOON_RADIUS_M, 0, 0]) and np.allclose(
        ours[1], [0, MOON_RADIUS_M + 10, 0]
    )
    la, lo, hh = body_fixed_to_latlon(ours)
    assert np.allclose(la, lat, atol=1e-10) and np.allclose(hh, h, atol=1e-6)
    assert np.allclose(lo[:-1], lon[:-1], atol=1e-10)  # (the pole has no longitude)


@pytest.mark.parametrize("crs, site_latlon", [(POLAR, PAPER_SITE), (KEPLER_WKT, (8.05, -37.94))])
def test_scene_points_land_where_proj_puts_them(crs, site_latlon):
    """Scene points near the site (CRS x, y; z = h - r^2/2R) map to where PROJ puts their
    latitude, longitude and height, within the scene's documented approximation."""
    from nodes.fusion.blend import site_xy

    xs, ys = site_xy(crs, *site_latlon)
    f = site_frame({"x": xs, "y": ys}, crs)
    assert abs(f.lat_deg - site_latlon[0]) < 1e-9 and abs(f.lon_deg - site_latlon[1]) < 1e-9
    # the site point itself, exactly
    want, _, _ = proj_body_fixed(crs, [xs], [ys], [0.0])
    assert np.abs(f.to_body_fixed([xs, ys, 0.0]) - want[0]).max() < 1e-6
    # points up to 1.5 km away, heights to 60 m
    dx = np.array([800.0, -300.0, 0.0, 1000.0, -1200.0])
    dy = np.array([600.0, 0.0, -1500.0, 1000.0, 400.0])
    h = np.array([40.0, -60.0, 0.0, 25.0, 0.0])
    want, _, _ = proj_body_fixed(crs, xs + dx, ys + dy, h)
    r2 = dx**2 + dy**2
    got = f.to_body_fixed(np.stack([xs + dx, ys + dy, h - r2 / (2 * MOON_RADIUS_M)], 1))
    err = np.linalg.norm(got - want, axis=1)
    # the scene ignores the horizontal shift h r / R and the CRS's scale error (k - 1) r
    # (k = 1.000024 at the polar site): a few cm here; a wrong axis would be 100s of m off
    bound = np.abs(h) * np.sqrt(r2) / MOON_RADIUS_M + 3e-5 * np.sqrt(r2) + 2e-3
    assert np.all(err < bound), (err, bound)
    # and back
    assert np.allclose(
        f.from_body_fixed(got),
        np.stack([xs + dx, ys + dy, h - r2 / (2 * MOON_RADIUS_M)], 1),
        atol=1e-7,
    )


def test_pose_round_trip_and_nadir_axis():
    from nodes.fusion.blend import site_xy

    xs, ys = site_xy(POLAR, *PAPER_SITE)
    f = site_frame({"x": xs, "y": ys}, POLAR)
    rng = np.random.default_rng(4)
    for _ in range(5):
        C = np.array([xs, ys, 0.0]) + rng.normal(0, 3000, 3) + [0, 0, 12000]
        R = look_at(C, C + rng.normal(0, 1, 3) - [0, 0, 3])
        Rb, Cb = f.pose_to("moon_body_fixed", R, C)
        assert np.allclose(Rb @ Rb.T, np.eye(3), atol=1e-12) and np.linalg.det(Rb) > 0
        # the camera axis in body-fixed is the scene axis carried over
        assert np.allclose(Rb[2], f.axes @ R[2], atol=1e-12)
        R2, C2 = f.pose_from("moon_body_fixed", Rb, Cb)
        assert np.abs(R2 - R).max() < 1e-12 and np.abs(C2 - C).max() < 1e-8
    # a camera 1 km straight above the site, looking down: its axis points at the Moon's centre
    C = np.array([xs, ys, 1000.0])
    Rb, Cb = f.pose_to("moon_body_fixed", look_at(C, (xs, ys, 0.0)), C)
    assert abs(np.linalg.norm(Cb) - (MOON_RADIUS_M + 1000.0)) < 1e-6
    assert np.allclose(Rb[2], -Cb / np.linalg.norm(Cb), atol=1e-12)
    lat, lon, hgt = body_fixed_to_latlon(Cb)
    assert abs(lat - PAPER_SITE[0]) < 1e-9 and abs(lon - PAPER_SITE[1]) < 1e-9
    with pytest.raises(FrameError):
        f.pose_to("j2000", R, C)


def polar_scene():
    """A 100 m base and a 0.3 m site with craters, at the paper's polar site (CRS 30135)."""
    from nodes.fusion.blend import site_xy

    xs, ys = site_xy(POLAR, *PAPER_SITE)
    rng = np.random.default_rng(2)
    base = np.zeros((120, 120), np.float32)
    add_craters(base, 100.0, rng, 30, 300.0, 3000.0)
    b = Raster(base, xs - 6000.0, ys + 6000.0, 100.0)
    hs = resample(b, xs - 45.0, ys + 45.0, 0.3, (300, 300))
    add_craters(hs, 0.3, rng, 80, 1.0, 15.0, taper(hs.shape))
    layers = [
        Layer("base", 0, 100.0, xs - 5950.0, ys + 5950.0, base),
        Layer("site", 2, 0.3, xs - 44.85, ys + 44.85, hs),
    ]
    return build_scene(layers, {"x": xs, "y": ys}, MOON_RADIUS_M, 135.0, 15.0, True, POLAR)


def test_a_pose_in_either_frame_renders_the_same_image(tmp_path):
    s = polar_scene()
    f = s.site_frame
    r = Renderer(s, PinholeCamera.from_fov(96, 80, 50.0, (-0.03, 0.0, 0.0, 0.0, 0.0)), seed=3)
    site = np.array([s.site["x"], s.site["y"], float(s.height(s.site["x"], s.site["y"]))])
    for C in (site + [300.0, -400.0, 1500.0], site + [5.0, 3.0, 30.0]):
        R = look_at(C, site)
        Rb, Cb = f.pose_to("moon_body_fixed", R, C)
        a, fa, _, fr_a = serve(r, {"t": 4.5, "R": R.tolist(), "C": C.tolist()})
        b, fb, _, fr_b = serve(
            r, {"t": 4.5, "R": Rb.tolist(), "C": Cb.tolist(), "frame": "moon_body_fixed"}
        )
        assert (fr_a, fr_b) == ("site_enu", "moon_body_fixed") and b["frame"] == "moon_body_fixed"
        assert fa.image.max() > 1000 and np.isfinite(fa.range).mean() > 0.9
        assert np.array_equal(fa.image, fb.image)
        assert np.allclose(fa.range, fb.range, rtol=1e-6, equal_nan=True)
        # the reply's pose is the request's, in the request's frame
        assert np.allclose(b["C"], Cb, atol=1e-6) and np.allclose(b["R"], Rb, atol=1e-12)
        assert np.allclose(a["C"], C) and abs(a["altitude_m"] - b["altitude_m"]) < 1e-6
    with pytest.raises(RequestError, match="frame"):
        serve(r, {"t": 0.0, "R": np.eye(3).tolist(), "C": [0, 0, 1], "frame": "ecef"})
    # a descent written in body-fixed poses: back in the scene they are the trajectory's
    poses = descent(site, 3, h0=2000.0, offset_m=500.0)
    out = tmp_path / "descent"
    render_descent(
        Renderer(s, PinholeCamera.from_fov(32, 32, 50.0)),
        poses,
        out,
        write_range=False,
        frame="moon_body_fixed",
    )
    doc = json.loads((out / "poses.json").read_text())
    assert doc["pose_frame"] == "moon_body_fixed"
    sf = doc["site_frame"]
    A, origin = np.array(sf["axes"]), np.array(sf["origin_m"])
    s0 = np.array([*sf["site_xy"], 0.0])
    for rec, p in zip(doc["frames"], poses, strict=True):
        assert np.allclose(s0 + (np.array(rec["C"]) - origin) @ A, p.C, atol=1e-6)
        assert np.allclose(np.array(rec["R"]) @ A, p.R, atol=1e-12)
        assert abs(np.linalg.norm(rec["C"]) - MOON_RADIUS_M - p.C[2]) < 5.0  # ~ z above the sphere
    rows = (out / "poses.csv").read_text().splitlines()
    assert rows[0].endswith(",pose_frame") and rows[1].endswith(",moon_body_fixed")
    assert np.allclose(
        [float(v) for v in rows[1].split(",")[2:5]], doc["frames"][0]["C"], atol=1e-3
    )


def test_a_tile_set_without_a_lunar_crs_needs_the_site_latlon():
    s = {"x": 100.0, "y": -50.0, "lat": 8.12, "lon": -38.01}
    f = site_frame(s, "bin")
    # grid north is true north there: a point 1 km north is 1 km further along the meridian
    up = f.to_body_fixed([100.0, 950.0, 0.0])
    lat, lon, _ = body_fixed_to_latlon(up)
    assert abs(lat - (8.12 + np.degrees(1000.0 / MOON_RADIUS_M))) < 1e-6 and abs(lon + 38.01) < 1e-9
    with pytest.raises(FrameError, match="lat/lon"):
        site_frame({"x": 0.0, "y": 0.0}, "bin")
