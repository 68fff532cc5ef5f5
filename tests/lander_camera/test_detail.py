"""Texture to touchdown (nodes/lander_camera/detail.py): dequantised heights, procedural
detail that continues the DEM's spectrum, seamless and deterministic, rendered."""

from __future__ import annotations

import numpy as np
import pytest

from nodes.lander_camera import detail as dt
from nodes.lander_camera.camera import PinholeCamera, look_at
from nodes.lander_camera.render import Renderer
from nodes.lander_camera.scene import Layer, load_scene, sample_bilinear
from nodes.lander_camera.testset import make_tileset


def fractal_site(n=256, res=0.3, beta=3.0, seed=4):
    """A self-affine surface with P(k) = 1e-4 k^-beta at all wavelengths, (n, n) at res."""
    h = dt.fractal_noise(n, res, beta, 1e-4, 0.0, seed)
    return Layer("site", 2, res, -(n - 1) * res / 2, (n - 1) * res / 2, h.astype(np.float32))


def test_dequantise_removes_the_terraces_and_keeps_the_data():
    yy, xx = np.mgrid[0:300, 0:300] * 48.0
    truth = (
        40 * np.sin(xx / 2500.0) * np.cos(yy / 3100.0) + 0.004 * xx + 12 * np.sin((xx + yy) / 900.0)
    )
    quant = np.round(truth / 0.5) * 0.5
    assert dt.quantisation_step(quant) == 0.5 and dt.quantisation_step(truth) == 0.0
    deq = dt.dequantise(quant.astype(np.float32), 0.5)
    assert np.abs(deq - quant).max() <= 0.25 + 1e-4  # still rounds to the data
    rmse_q = np.sqrt(np.mean((quant - truth) ** 2))
    rmse_d = np.sqrt(np.mean((deq - truth) ** 2))
    assert rmse_q > 0.13 and rmse_d < rmse_q, (rmse_q, rmse_d)
    # what the shading sees: the slopes (steps and flats in the quantised heights)
    gt = np.diff(truth, axis=1)
    slope_q = np.sqrt(np.mean((np.diff(quant, axis=1) - gt) ** 2))
    slope_d = np.sqrt(np.mean((np.diff(deq.astype(np.float64), axis=1) - gt) ** 2))
    assert slope_d < 0.35 * slope_q, (slope_q, slope_d)
    # terraces: runs of equal heights along x
    flat_q = np.mean(np.diff(quant, axis=1) == 0)
    flat_d = np.mean(np.abs(np.diff(deq, axis=1)) < 1e-4)
    assert flat_q > 0.25 and flat_d < 0.15 * flat_q, (flat_q, flat_d)


def test_detail_continues_the_spectrum_below_the_cell():
    src = fractal_site()
    beta, A = dt.spectrum_fit(src.height, src.res)
    assert abs(beta - 3.0) < 0.3
    d = dt.detail_layer(src, (0.0, 0.0), 60.0, 4, seed=7)
    assert abs(d.res - 0.075) < 1e-12
    core = d.height[100:-100, 100:-100]  # inside the taper
    k, P = dt.radial_spectrum(core[:512, :512], d.res)
    kn = 0.5 / src.res
    band = (k > 1.3 * kn) & (k < 3.5 * kn)
    slope = -np.polyfit(np.log(k[band]), np.log(P[band]), 1)[0]
    assert abs(slope - beta) < 0.5, (slope, beta)
    # the level continues too: the detail's power where it starts, against the law
    ratio = np.median(P[band] / (A * k[band] ** -beta))
    assert 0.5 < ratio < 2.0, ratio


def test_detail_is_seamless_deterministic_and_without_creases():
    src = fractal_site()
    a = dt.detail_layer(src, (1.0, -2.0), 40.0, 4, seed=1)
    b = dt.detail_layer(src, (1.0, -2.0), 40.0, 4, seed=1)
    c = dt.detail_layer(src, (1.0, -2.0), 40.0, 4, seed=2)
    assert np.array_equal(a.height, b.height) and not np.array_equal(a.height, c.height)
    xmin, xmax, ymin, ymax = a.box
    edge_x = np.linspace(xmin, xmax, 400)
    for y in (ymin, ymax):
        on = sample_bilinear(a.height, a.x0, a.y0, a.res, edge_x, np.full_like(edge_x, y))
        under = sample_bilinear(
            src.height, src.x0, src.y0, src.res, edge_x, np.full_like(edge_x, y)
        )
        assert np.abs(on - under).max() < 1e-4
    # along a row in the middle: the bilinear source bends only on its cell edges (every 4th
    # fine sample), the detail everywhere
    y = 0.5 * (ymin + ymax)
    xs = xmin + 6.0 + np.arange(300) * a.res  # on the source grid, inside the taper

    def crease_share(L):
        z = sample_bilinear(L.height, L.x0, L.y0, L.res, xs, np.full_like(xs, y)).astype(np.float64)
        d2 = np.abs(np.diff(z, 2))
        phase = np.round((xs[1:-1] - src.x0) / a.res).astype(int) % 4
        return d2[phase == 0].sum() / d2.sum()

    assert crease_share(src) > 0.9
    assert crease_share(a) < 0.45


def test_a_low_frame_renders_the_detail(tmp_path):
    idx = make_tileset(
        tmp_path,
        base="synthetic",
        site_size_m=40.0,
        base10_size_m=600.0,
        synthetic_size_m=6000.0,
        seed=6,
    )
    plain = load_scene(idx, 135.0, 20.0)
    fine = load_scene(idx, 135.0, 20.0, detail={"size_m": 20.0, "factor": 4, "seed": 3})
    assert fine.layers[0].name == "site+detail" and abs(fine.layers[0].res - 0.075) < 1e-12
    g = np.array([fine.site["x"], fine.site["y"], 0.0])
    g[2] = float(fine.height(g[0], g[1]))
    C = g + [1.0, -1.5, 6.0]
    R = look_at(C, g)
    cam = PinholeCamera.from_fov(64, 64, 50.0)
    f = Renderer(fine, cam, noise=False, lod_bias=0.0).render(R, C)
    f0 = Renderer(plain, cam, noise=False, lod_bias=0.0).render(R, C)
    ok = np.isfinite(f.range.ravel())
    X = C + (cam.rays().reshape(-1, 3).astype(np.float64) @ R)[ok] * f.range.ravel()[ok, None]
    assert np.mean(np.abs(X[:, 2] - fine.height(X[:, 0], X[:, 1])) < 2e-3) > 0.99
    assert (f.layer == 0).mean() > 0.9  # the camera sees the detail layer
    # the shading differs pixel to pixel, beyond what the 0.3 m grid gives
    g1 = np.abs(np.diff(f.radiance, axis=1)).mean()
    g0 = np.abs(np.diff(f0.radiance, axis=1)).mean()
    assert g1 > 1.3 * g0, (g1, g0)
    with pytest.raises(Exception, match="outside the tiles"):
        load_scene(idx, 135.0, 20.0, detail={"centre": (1e6, 0.0), "size_m": 20.0})
