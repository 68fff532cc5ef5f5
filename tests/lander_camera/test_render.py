"""Correctness of the lander camera: geometry, prioritisation, shadows, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nodes.lander_camera.camera import PinholeCamera, look_at
from nodes.lander_camera.render import Renderer
from nodes.lander_camera.scene import Layer, build_scene
from nodes.lander_camera.testset import add_craters, resample, taper
from nodes.lib.geotiff import Raster


def crater_scene(sun_az=135.0, sun_el=20.0, site_bump=0.0, curvature=True):
    """100 m base (20 km), 10 m base (3 km) and 0.3 m site (150 m), all with craters."""
    rng = np.random.default_rng(1)
    base = np.zeros((200, 200), np.float32)
    add_craters(base, 100.0, rng, 40, 500.0, 5000.0)
    b = Raster(base, -10000.0, 10000.0, 100.0)
    h10 = resample(b, -1500.0, 1500.0, 10.0, (300, 300))
    add_craters(h10, 10.0, rng, 150, 30.0, 300.0, taper(h10.shape))
    r10 = Raster(h10, -1500.0, 1500.0, 10.0)
    hs = resample(r10, -75.0, 75.0, 0.3, (500, 500))
    w = taper(hs.shape)
    add_craters(hs, 0.3, rng, 120, 1.0, 20.0, w)
    hs += site_bump * w
    layers = [
        Layer("base", 0, 100.0, -9950.0, 9950.0, base),
        Layer("base10", 1, 10.0, -1495.0, 1495.0, h10),
        Layer("site", 2, 0.3, -74.85, 74.85, hs),
    ]
    return build_scene(layers, {"x": 0.0, "y": 0.0}, 1737400.0, sun_az, sun_el, curvature)


@pytest.fixture(scope="module")
def scene():
    return crater_scene()


def world_rays(cam, R):
    return cam.rays().reshape(-1, 3).astype(np.float64) @ R  # rows: R^T d


@pytest.mark.parametrize(
    "C, target",
    [
        ((3000.0, -4000.0, 6000.0), (0.0, 0.0, 0.0)),  # high, oblique, all three layers
        ((-60.0, 40.0, 120.0), (10.0, -5.0, 0.0)),  # low over the site
    ],
)
def test_range_hits_lie_on_the_dem(scene, C, target):
    cam = PinholeCamera.from_fov(160, 120, 55.0, (-0.08, 0.02, 0.001, -0.001, 0.0))
    r = Renderer(scene, cam, noise=False, lod_bias=0.0)  # finest level: the DEM itself
    R = look_at(C, target)
    rad, rng, lay = r.trace(R, np.array(C))
    ok = np.isfinite(rng.ravel())
    assert ok.mean() > 0.9
    X = np.array(C) + world_rays(cam, R)[ok] * rng.ravel()[ok, None]
    dz = X[:, 2] - scene.height(X[:, 0], X[:, 1])
    # vertical walls at the seams between layers are the only hits off the heightfield
    assert np.mean(np.abs(dz) < 2e-3) > 0.995, np.percentile(np.abs(dz), [50, 99, 100])
    # and the hits project back onto their pixels through the distorted camera
    uv = cam.project(R, np.array(C), X)
    v, u = np.nonzero(ok.reshape(rng.shape))
    assert np.abs(uv - np.stack([u, v], 1)).max() < 1e-3


def test_level_of_detail_stays_near_the_surface(scene):
    """At altitude the band-limited levels are hit; they stay within a pixel footprint."""
    cam = PinholeCamera.from_fov(128, 128, 50.0)
    r = Renderer(scene, cam, noise=False, lod_bias=1.0)
    C = np.array([0.0, -3000.0, 8000.0])
    R = look_at(C, (0.0, 0.0, 0.0))
    _, rng, _ = r.trace(R, C)
    ok = np.isfinite(rng.ravel())
    X = C + world_rays(cam, R)[ok] * rng.ravel()[ok, None]
    dz = np.abs(X[:, 2] - scene.height(X[:, 0], X[:, 1]))
    footprint = rng.ravel()[ok] * cam.pixel_angle
    assert np.median(dz / footprint) < 0.5


def test_pixel_over_the_site_sees_the_fine_tile():
    s = crater_scene(site_bump=5.0)  # the site stands 5 m above the 10 m base under it
    site = [i for i, L in enumerate(s.layers) if L.name == "site"][0]
    b10 = [i for i, L in enumerate(s.layers) if L.name == "base10"][0]
    cam = PinholeCamera.from_fov(64, 64, 40.0)
    C = np.array([30.0, -40.0, 400.0])
    R = look_at(C, (0.0, 0.0, 0.0))
    for lod_bias in (0.0, 1.0):
        _, rng, lay = Renderer(s, cam, noise=False, lod_bias=lod_bias).trace(R, C)
        centre = lay[24:40, 24:40]
        assert np.all(centre == site)
        d = world_rays(cam, R).reshape(64, 64, 3)[32, 32]
        X = C + d * rng[32, 32]
        L10 = s.layers[b10]
        z10 = L10.height[
            int(round((L10.y0 - X[1]) / L10.res)), int(round((X[0] - L10.x0) / L10.res))
        ]
        assert abs(X[2] - s.height(X[0], X[1])) < 0.05 * (1 + 4 * lod_bias)
        assert X[2] - z10 > 3.0  # not the 10 m tile under it
    # and outside the site the 10 m base is seen
    C2 = np.array([600.0, 600.0, 300.0])
    _, _, lay2 = Renderer(s, cam, noise=False).trace(look_at(C2, (600.0, 600.0, 0.0)), C2)
    assert np.all(lay2 == b10)


def ridge_scene(sun_el, slope, H=20.0, az=90.0, outside=False):
    """Ground z = slope * x (1 m samples), a N-S ridge of height H at x in [-2, 2] (or east
    of the site, in the 10 m base, if ``outside``); the sun in the east (az 90) or west."""
    x = np.arange(-400, 401, dtype=np.float64)
    g = np.tile((slope * x)[None, :], (200, 1)).astype(np.float32)
    xs = np.arange(-200, 201) * 0.5
    fine = np.tile((slope * xs)[None, :], (100, 1)).astype(np.float32)
    if outside:
        g[:, (x >= 150) & (x <= 154)] = H
        layers = [
            Layer("base", 0, 1.0, -400.0, 100.0, g),
            Layer("site", 2, 0.5, -100.0, 25.0, fine),
        ]
    else:
        g[:, np.abs(x) <= 2] = H
        layers = [Layer("base", 0, 1.0, -400.0, 100.0, g)]
    return build_scene(layers, {"x": 0.0, "y": 0.0}, 1737400.0, az, sun_el, curvature=False)


def shadow_end_predicted(H, x_corner, sun_el, slope):
    # ground point (x, slope x) whose ray to the sun (east) grazes the corner (x_corner, H)
    te = math.tan(math.radians(sun_el))
    return (H - te * x_corner) / (slope - te)


@pytest.mark.parametrize(
    "sun_el, slope", [(10.0, 0.0), (10.0, math.tan(math.radians(3.0))), (1.5, 0.0), (1.5, -0.01)]
)
def test_shadow_length_matches_the_sun_elevation(sun_el, slope):
    H = 20.0 if sun_el > 5 else 2.0
    s = ridge_scene(sun_el, slope, H=H)
    x_end = shadow_end_predicted(H, -2.0, sun_el, slope)
    # seen by a nadir camera over the shadow's end, range back-projected to the ground
    cam = PinholeCamera.from_fov(400, 40, 60.0)
    C = np.array([x_end + 10.0, 0.0, 300.0])
    R = look_at(C, (x_end + 10.0, 0.0, 0.0))
    # (the geometry of the cast shadow: without the ambient light in it)
    rad, rng, _ = Renderer(s, cam, noise=False, lod_bias=0.0, ambient=0.0).trace(R, C)
    X = C + world_rays(cam, R).reshape(40, 400, 3)[20] * rng[20, :, None]
    dark = rad[20] < 0.5 * np.median(rad[20][rad[20] > 0])
    west = X[:, 0] < -2.5
    measured = X[west & dark, 0].min()  # the shadow's far (western) end
    assert abs(measured - x_end) < 1.0 + 0.01 * abs(x_end), (measured, x_end)


def test_ridge_outside_the_site_shades_the_site():
    """A ridge in the base east of the site tile casts its shadow into the site."""
    sun_el, H = 10.0, 20.0
    s = ridge_scene(sun_el, 0.0, H=H, outside=True)
    site = [i for i, L in enumerate(s.layers) if L.name == "site"][0]
    lit = s.level_view(s.lflat, site, 0)
    L = s.layers[site]
    x = L.x0 + np.arange(lit.shape[1]) * L.res
    x_end = 150.0 - H / math.tan(math.radians(sun_el))  # about 36.6 m: inside the site
    row = lit[50]
    # penumbra of the solar disc: +-3 m here; its middle is the shadow of the disc centre
    half = x[np.argmax(row < 0.5)]
    assert abs(half - x_end) < 1.0, (half, x_end)
    assert np.all(row[x > x_end + 4] < 0.01) and np.all(row[x < x_end - 4] > 0.99)


def test_same_pose_gives_the_same_image(scene):
    cam = PinholeCamera.from_fov(96, 96, 50.0, (-0.05, 0.0, 0.0, 0.0, 0.0))
    r = Renderer(scene, cam, noise=True, seed=7)
    C = np.array([500.0, -800.0, 2500.0])
    R = look_at(C, (0.0, 0.0, 0.0))
    a, b = r.render(R, C, t=12.5), r.render(R, C, t=12.5)
    assert a.image.dtype == np.uint16 and a.image.max() > 1000
    assert np.array_equal(a.image, b.image)
    assert np.array_equal(a.range, b.range, equal_nan=True)
    c = r.render(R, C, t=12.6)  # another time: other noise, same scene
    assert not np.array_equal(a.image, c.image)
    assert np.array_equal(a.range, c.range, equal_nan=True)
    assert abs(a.altitude_m - (C[2] - float(scene.height(C[0], C[1])))) < 1e-6


def test_curvature_drops_the_surface_by_r2_over_2R():
    """A flat layer seen in the site's tangent frame falls away as r^2 / 2R."""
    flat = np.zeros((401, 401), np.float32)
    s = build_scene(
        [Layer("flat", 0, 100.0, -20000.0, 20000.0, flat)],
        {"x": 0.0, "y": 0.0},
        1737400.0,
        90.0,
        10.0,
        curvature=True,
    )
    for x, y in [(0.0, 0.0), (10000.0, 0.0), (-12000.0, 15000.0)]:
        assert abs(s.height(x, y) + (x * x + y * y) / (2 * 1737400.0)) < 1e-3
    # and the camera sees it there: an oblique ray hits below the tangent plane
    cam = PinholeCamera.from_fov(8, 8, 10.0)
    C = np.array([0.0, 0.0, 1000.0])
    R = look_at(C, (15000.0, 0.0, 0.0), up=(0.0, 0.0, 1.0))
    _, rng, _ = Renderer(s, cam, noise=False, lod_bias=0.0).trace(R, C)
    X = C + world_rays(cam, R).reshape(8, 8, 3)[4, 4] * rng[4, 4]
    assert abs(X[2] + (X[0] ** 2 + X[1] ** 2) / (2 * 1737400.0)) < 0.05 and X[2] < -30.0


@pytest.mark.parametrize("lod_bias", [0.0, 1.0])
def test_block_free_distance_changes_nothing(scene, lod_bias):
    """The common free distance of 8x8 pixel blocks is conservative: the same image."""
    cam = PinholeCamera.from_fov(96, 80, 60.0, (-0.1, 0.02, 0.0, 0.0, 0.0))
    for C, target in [
        ((3000.0, -4000.0, 6000.0), (0.0, 0.0, 0.0)),
        ((-60.0, 40.0, 30.0), (400.0, -300.0, -40.0)),  # grazing, horizon
        ((10.0, 5.0, 8.0), (12.0, 3.0, 0.0)),
    ]:
        R = look_at(C, target, up=(0.0, 0.0, 1.0) if C[2] < 50 else (0.0, 1.0, 0.0))
        a = Renderer(scene, cam, noise=False, lod_bias=lod_bias, block=0).trace(R, np.array(C))
        b = Renderer(scene, cam, noise=False, lod_bias=lod_bias, block=8).trace(R, np.array(C))
        assert np.array_equal(np.isfinite(a[1]), np.isfinite(b[1]))
        ok = np.isfinite(a[1])
        assert np.allclose(a[1][ok], b[1][ok], rtol=1e-6, atol=1e-4)
        assert np.array_equal(a[2], b[2])


def test_tiles_and_threads_change_nothing(scene):
    """The work queue of pixel tiles: any tile size (also ones that do not divide the image
    or the 8 px blocks) and any number of threads give the same image, bit for bit."""
    import numba

    cam = PinholeCamera.from_fov(100, 70, 55.0, (-0.06, 0.01, 0.0, 0.0, 0.0))
    C = np.array([400.0, -700.0, 900.0])
    R = look_at(C, (0.0, 0.0, 0.0))
    ref = Renderer(scene, cam, noise=False, tile=32).trace(R, C)
    n0 = numba.get_num_threads()
    try:
        for tile, threads in [(1, n0), (7, n0), (16, 1), (100, n0), (13, 1)]:
            numba.set_num_threads(threads)
            got = Renderer(scene, cam, noise=False, tile=tile).trace(R, C)
            for a, b in zip(ref, got, strict=True):
                assert np.array_equal(a, b, equal_nan=True), (tile, threads)
    finally:
        numba.set_num_threads(n0)
    assert np.isfinite(ref[1]).mean() > 0.9


def test_umbra_gets_the_ambient_light_and_nothing_else():
    """The shadow behind a ridge: black without the ambient term, A ambient (1 + n_z) / 2
    with it (level ground: A ambient); sunlit pixels gain exactly the same, and the auto
    exposure still meters on the sunlit ground."""
    sun_el, H = 10.0, 20.0
    s = ridge_scene(sun_el, 0.0, H=H)
    x_end = shadow_end_predicted(H, -2.0, sun_el, 0.0)
    cam = PinholeCamera.from_fov(200, 20, 60.0)
    C = np.array([x_end + 10.0, 0.0, 150.0])
    R = look_at(C, (x_end + 10.0, 0.0, 0.0))
    r0 = Renderer(s, cam, noise=False, lod_bias=0.0, ambient=0.0)
    r1 = Renderer(s, cam, noise=False, lod_bias=0.0, ambient=2e-3)
    a, rng, _ = r0.trace(R, C)
    b, _, _ = r1.trace(R, C)
    X = C + world_rays(cam, R).reshape(20, 200, 3)[10] * rng[10, :, None]
    umbra = (X[:, 0] < -3.0) & (X[:, 0] > x_end + 4.0)  # behind the ridge, off the penumbra
    assert umbra.sum() > 20
    assert np.all(a[10, umbra] == 0.0)
    assert np.allclose(b[10, umbra], 0.12 * 2e-3, rtol=1e-5)
    flat = np.abs(X[:, 0]) > 3.0  # level ground, lit or not
    assert np.allclose((b - a)[10, flat], 0.12 * 2e-3, rtol=1e-4, atol=1e-9)
    fa, fb = r0.render(R, C), r1.render(R, C)
    assert abs(fb.full_scale / fa.full_scale - 1.0) < 0.01
    assert fa.image[10, umbra].max() == 0 and fb.image[10, umbra].min() > 0
    with pytest.raises(ValueError, match="ambient"):
        Renderer(s, cam, ambient=-1e-3)
