"""The renderer against the truth: where points appear, depths, the sensor output."""

import numpy as np
import pytest
from scipy import ndimage

from nodes.lib.calibration import project
from nodes.lib.debayer import bayer_to_gray_half
from sim.render import HeightfieldCaster
from sim.terrain import bake_radiance


def _marked_caster(sc, points, sigma=0.0015):
    """A caster whose radiance has dark Gaussian markers at ``points`` (N, 2) on uniform
    albedo, so their image centroids can be measured."""
    t = sc.terrain
    alb = t.albedo.copy()
    xs, ys = t.coords()
    for x, y in points:
        w = (np.abs(xs - x) < 0.02)[None, :] & (np.abs(ys - y) < 0.02)[:, None]
        alb[w] = 0.5
        g = np.exp(-((xs[None, :] - x) ** 2 + (ys[:, None] - y) ** 2) / (2 * sigma**2))
        alb -= (0.4 * g * w).astype(np.float32)
    saved = t.albedo
    t.albedo = alb
    try:
        # shading would shift the centroid on slopes: light the markers evenly
        rad = bake_radiance(t, lamps=(), ambient=1.0)
    finally:
        t.albedo = saved
    return HeightfieldCaster(t.height, t.x0, t.y0, t.res, rad)


def _centroid_errors(img, uv, r=8):
    err = []
    for u, v in uv:
        u0, v0 = int(round(u)), int(round(v))
        win = img[v0 - r : v0 + r + 1, u0 - r : u0 + r + 1]
        wgt = np.clip(np.nanmax(win) - win, 0, None)
        wgt[wgt < 0.1 * wgt.max()] = 0
        cy, cx = ndimage.center_of_mass(wgt)
        err.append(np.hypot(u0 - r + cx - u, v0 - r + cy - v))
    return np.array(err)


def test_truth_points_land_where_the_calibration_projects_them(sc3):
    t = sc3.terrain
    cam = sc3.rig.cameras[0]
    station = 2
    R, C = sc3.true_pose(station, cam.name)
    # points across the image, including the big crater's wall (heights differ)
    ua = sc3.plan.usable_area
    rng = np.random.default_rng(0)
    pts = np.column_stack(
        [rng.uniform(ua[0] + 0.05, ua[2] - 0.05, 12), rng.uniform(ua[1] + 0.05, ua[3] - 0.05, 12)]
    )
    X = np.column_stack([pts, t.height_at(pts[:, 0], pts[:, 1])])
    uv = project(cam.K, cam.dist, R, C, X)
    keep = (
        (uv[:, 0] > 15)
        & (uv[:, 0] < cam.width - 15)
        & (uv[:, 1] > 15)
        & (uv[:, 1] < cam.height - 15)
    )
    assert keep.sum() >= 4
    pts, X, uv = pts[keep], X[keep], uv[keep]
    img = _marked_caster(sc3, pts).radiance_image(
        cam.K, cam.dist, R, C, cam.width, cam.height, ss=4
    )
    # a blob's centroid is itself biased by the perspective of a sloped surface
    err = _centroid_errors(img, uv)
    assert err.max() < 0.1 and err.mean() < 0.05, err
    # and at half resolution (2x2 binning, as the camera node does) with CameraModel.half()
    half = cam.half()
    img2 = img.reshape(cam.height // 2, 2, cam.width // 2, 2).mean(axis=(1, 3))
    err2 = _centroid_errors(img2, project(half.K, half.dist, R, C, X), r=5)
    assert err2.max() < 0.1 and err2.mean() < 0.05, err2
    # the heights matter: projecting at the wrong height would miss by far more
    dz = np.abs(X[:, 2] - X[:, 2].mean()).max()
    assert dz > 0.005


def test_pixel_rays_hit_the_projected_truth_points(sc3):
    """The renderer's ray through project(X) hits X: geometry exact to micrometres."""
    t = sc3.terrain
    for cam in sc3.rig.cameras:
        R, C = sc3.true_pose(1, cam.name)
        v, u = np.mgrid[10 : cam.height - 10 : 23, 10 : cam.width - 10 : 29]
        uv0 = np.column_stack([u.ravel(), v.ravel()]).astype(float) + 0.37
        P = sc3.caster.cast_pixels(cam.K, cam.dist, R, C, uv0)
        assert np.isfinite(P).all()
        # the hits are on the surface and project back onto their pixels
        assert np.abs(P[:, 2] - t.height_at(P[:, 0], P[:, 1])).max() < 1e-6
        assert np.abs(project(cam.K, cam.dist, R, C, P) - uv0).max() < 1e-4


def test_true_depth_agrees_with_the_height_field(sc3):
    cam = sc3.rig.cameras[1].half()
    R, C = sc3.true_pose(3, cam.name)
    d = sc3.true_depth(cam.K, cam.dist, R, C, cam.width, cam.height)
    assert d.shape == (cam.height, cam.width) and d.dtype == np.float32
    assert np.isfinite(d).mean() > 0.99
    import cv2

    v, u = np.mgrid[0 : cam.height : 7, 0 : cam.width : 7]
    n = cv2.undistortPoints(
        np.column_stack([u.ravel(), v.ravel()]).astype(np.float64).reshape(-1, 1, 2),
        cam.K,
        cam.dist,
    ).reshape(-1, 2)
    z = d[v.ravel(), u.ravel()].astype(np.float64)
    Xc = np.column_stack([n * z[:, None], z])
    X = Xc @ R + C  # camera -> bin: R^T x + C
    h = sc3.terrain.height_at(X[:, 0], X[:, 1])
    ok = np.isfinite(z)
    # float32 depth of ~2.5 m carries ~0.1 mm of rounding
    assert np.abs(X[ok, 2] - h[ok]).max() < 3e-4


def test_caster_hits_a_tilted_plane_exactly():
    res = 0.01
    ys, xs = np.mgrid[0:200, 0:300] * res
    h = (0.1 * xs - 0.05 * ys).astype(np.float32)
    c = HeightfieldCaster(h, 0.0, 0.0, res)
    rng = np.random.default_rng(1)
    o = np.column_stack([rng.uniform(0.5, 2.5, 500), rng.uniform(0.5, 1.5, 500), np.full(500, 3.0)])
    d = np.column_stack([rng.normal(0, 0.2, 500), rng.normal(0, 0.2, 500), -np.ones(500)])
    t = c.cast(o, d)
    dn = d / np.linalg.norm(d, axis=1, keepdims=True)
    t_true = (0.1 * o[:, 0] - 0.05 * o[:, 1] - o[:, 2]) / (
        dn[:, 2] - 0.1 * dn[:, 0] + 0.05 * dn[:, 1]
    )
    p = o + t_true[:, None] * dn
    inside = (p[:, 0] > 0.01) & (p[:, 0] < 2.98) & (p[:, 1] > 0.01) & (p[:, 1] < 1.98)
    assert inside.mean() > 0.6
    assert np.isfinite(t[inside]).all()
    assert np.abs(t[inside] - t_true[inside]).max() < 1e-6
    outside = (p[:, 0] < -0.01) | (p[:, 0] > 3.0) | (p[:, 1] < -0.01) | (p[:, 1] > 2.0)
    assert np.isnan(t[outside]).all()


def test_frame_is_a_noisy_seeded_bayer_mosaic(sc3):
    f1 = sc3.render("cam0", 1)
    f2 = sc3.render("cam0", 1)
    b = f1["bayer"]
    assert b.dtype == np.uint8 and b.shape == (480, 640)
    assert np.array_equal(b, f2["bayer"])  # seeded
    gray = bayer_to_gray_half(b)
    assert 50 < gray.mean() < 180
    # RGGB: the sand is reddish, so R pixels are brighter than B pixels
    assert b[0::2, 0::2].mean() > 1.1 * b[1::2, 1::2].mean()
    # vignetting: corners darker than the centre
    h, w = gray.shape
    assert (
        gray[: h // 6, : w // 6].mean()
        < 0.95 * gray[h // 3 : 2 * h // 3, w // 3 : 2 * w // 3].mean()
    )
    # texture: contrast within every 3 mm (half-res) neighbourhood
    lap = np.abs(ndimage.laplace(gray.astype(float)))
    assert np.median(lap) > 2.0
    f3 = sc3.render("cam1", 1)
    assert f3["exposure_us"] != f1["exposure_us"]


def test_successive_frames_agree_through_the_true_geometry(sc3):
    """Warp station 2's image into station 1's with the true depth and poses: the texture
    must line up (what orientation and stereo rely on); with the nominal poses it lines up
    less well (the beam error is visible)."""
    import cv2

    cam = sc3.rig.cameras[0]
    half = cam.half()
    g1 = bayer_to_gray_half(sc3.render(cam.name, 1)["bayer"]).astype(np.float32)
    g2 = bayer_to_gray_half(sc3.render(cam.name, 2)["bayer"]).astype(np.float32)
    R1, C1 = sc3.true_pose(1, cam.name)
    R2, C2 = sc3.true_pose(2, cam.name)
    d = sc3.true_depth(half.K, half.dist, R1, C1, half.width, half.height)
    v, u = np.mgrid[0 : half.height, 0 : half.width]
    n = cv2.undistortPoints(
        np.column_stack([u.ravel(), v.ravel()]).astype(np.float64).reshape(-1, 1, 2),
        half.K,
        half.dist,
    ).reshape(-1, 2)
    z = d.ravel().astype(np.float64)
    X = np.column_stack([n * z[:, None], z]) @ R1 + C1

    def ncc(R, C):
        uv = project(half.K, half.dist, R, C, X).reshape(half.height, half.width, 2)
        w = cv2.remap(
            g2,
            uv[..., 0].astype(np.float32),
            uv[..., 1].astype(np.float32),
            cv2.INTER_LINEAR,
            borderValue=-1,
        )
        ok = (w >= 0) & np.isfinite(d)
        # compare the fine texture: remove the shading and vignetting (low frequencies)
        a = g1 - cv2.GaussianBlur(g1, (0, 0), 4)
        b = w - cv2.GaussianBlur(w, (0, 0), 4)
        ok &= ndimage.binary_erosion(ok, iterations=8)
        a, b = a[ok] - a[ok].mean(), b[ok] - b[ok].mean()
        return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum())), ok.mean()

    good, frac = ncc(R2, C2)
    assert frac > 0.5 and good > 0.85
    Rn, Cn = sc3.nominal_pose(cam.name, sc3.plan.stations[2])
    assert ncc(Rn, Cn)[0] < good - 0.03


@pytest.mark.parametrize("azimuth", ["+x", "-x", "+y", "-y"])
def test_cast_shadow_length_of_a_block(azimuth):
    """A 5 cm block under a 30 degree lamp shadows 5 / tan(30) = 8.7 cm behind it."""
    from sim.terrain import Lamp, lamp_shadow

    res = 0.001
    h = np.zeros((300, 300), np.float32)
    h[140:160, 140:160] = 0.05
    lamp = Lamp(azimuth, 30.0, 1.0)
    lit = lamp_shadow(h, res, lamp)
    line = {
        "+x": lit[150, 160:],
        "-x": lit[150, :140][::-1],
        "+y": lit[160:, 150],
        "-y": lit[:140, 150][::-1],
    }[azimuth]
    n_dark = int((line < 0.5).sum())
    assert n_dark * res == pytest.approx(0.05 / np.tan(np.radians(30)), abs=2 * res)
    assert lit[150, 150] == 1.0 and lit[10, 10] == 1.0


def test_images_are_free_of_aliasing(sc3):
    """The default 2x2 rays per pixel, binned to half resolution, are within a few per cent
    (of the texture's contrast) of a 6x6-supersampled reference: what remains of aliasing
    is far below the sensor noise."""
    cam = sc3.rig.cameras[0]
    R, C = sc3.true_pose(2, cam.name)
    # a 256 x 192 crop at the image corner, where distortion and obliquity are largest
    K = cam.K.copy()
    w, h = 256, 192

    def half(ss):
        r = sc3.caster.radiance_image(K, cam.dist, R, C, w, h, ss)
        return r.reshape(h // 2, 2, w // 2, 2).mean(axis=(1, 3))

    ref, img = half(6), half(sc3.supersample)
    contrast = (ref - ndimage.gaussian_filter(ref, 3)).std()
    assert np.sqrt(np.mean((img - ref) ** 2)) < 0.05 * contrast
