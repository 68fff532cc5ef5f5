"""The multi-image refinement of a DEM (nodes/fusion/refine.py) on frames of a known terrain:
a textured heightfield seen by five pinhole cameras, each pixel the albedo where its ray meets
the terrain."""

import numpy as np
import pytest

from nodes.fusion.dem import DemGrid, FusedDem
from nodes.fusion.refine import (
    View,
    median_sigma,
    precision_weighted,
    refine_fused,
    refine_heights,
)

RES = 0.003  # m, the DEM cell
GRID = DemGrid(x0=-0.3, y_top=0.3, res=RES, rows=200, cols=200)


def terrain(x, y):
    """Heights (m): a stone of 2 cm, a crater of 1 cm and swell."""
    stone = 0.02 * np.exp(-((x - 0.05) ** 2 + (y + 0.04) ** 2) / (2 * 0.012**2))
    crater = -0.01 * np.exp(-((x + 0.08) ** 2 + (y - 0.06) ** 2) / (2 * 0.02**2))
    return stone + crater + 0.004 * np.sin(x / 0.05) * np.cos(y / 0.07)


def albedo_sampler(seed=0, cell=0.0015, half=0.5):
    rng = np.random.default_rng(seed)
    import cv2

    tex = cv2.GaussianBlur(rng.normal(size=(int(2 * half / cell),) * 2), (0, 0), 1.0)
    tex = 128 + 60 * tex / tex.std()

    def sample(x, y):
        u = np.clip((x + half) / cell, 0, tex.shape[1] - 2)
        v = np.clip((half - y) / cell, 0, tex.shape[0] - 2)
        j, i = u.astype(int), v.astype(int)
        a, b = u - j, v - i
        return (tex[i, j] * (1 - a) + tex[i, j + 1] * a) * (1 - b) + (
            tex[i + 1, j] * (1 - a) + tex[i + 1, j + 1] * a
        ) * b

    return sample


def views(n=5, baseline=1.2, size=240, f=800.0, seed=0):
    """Frames from 2.5 m above, along x over ``baseline`` metres, looking down."""
    albedo = albedo_sampler(seed)
    K = np.array([[f, 0, size / 2 - 0.5], [0, f, size / 2 - 0.5], [0, 0, 1.0]])
    dist = np.array([-0.05, 0.02, 0.0, 0.0, 0.0])
    out = []
    for cx in np.linspace(-baseline / 2, baseline / 2, n):
        C = np.array([cx, 0.0, 2.5])
        R = np.diag([1.0, -1.0, -1.0])  # camera z down, x along the bin's x
        # look at the origin: tilt about the camera's y axis
        a = np.arctan2(cx, 2.5)
        Ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        R = Ry @ R
        # each pixel the mean of 3 x 3 rays over its area, as a sensor integrates
        v, u = (np.mgrid[0 : 3 * size, 0 : 3 * size].astype(np.float64) - 1.0) / 3.0
        # undistort by fixed-point iteration, then the ray in the bin frame
        xd, yd = (u - K[0, 2]) / f, (v - K[1, 2]) / f
        xn, yn = xd.copy(), yd.copy()
        for _ in range(10):
            r2 = xn**2 + yn**2
            rad = 1 + dist[0] * r2 + dist[1] * r2**2
            xn, yn = xd / rad, yd / rad
        d = np.stack([xn, yn, np.ones_like(xn)], -1) @ R  # R^T d
        t = (0.0 - C[2]) / d[..., 2]
        for _ in range(30):  # the ray's meeting with the heightfield
            X, Y = C[0] + t * d[..., 0], C[1] + t * d[..., 1]
            t = (terrain(X, Y) - C[2]) / d[..., 2]
        X, Y = C[0] + t * d[..., 0], C[1] + t * d[..., 1]
        img = albedo(X, Y).reshape(size, 3, size, 3).mean(axis=(1, 3))
        img = np.clip(np.round(img), 0, 255).astype(np.uint8)
        out.append(View(img, K, dist, R, C))
    return out


@pytest.fixture(scope="module")
def scene():
    xs, ys = GRID.cell_centres()
    truth = terrain(xs[None, :], ys[:, None])
    rng = np.random.default_rng(1)
    import cv2

    noise = cv2.GaussianBlur(rng.normal(size=truth.shape), (0, 0), 2.0)
    noisy = truth + 1.5e-3 * noise / noise.std()  # matching noise of a few cells
    return truth, noisy.astype(np.float32), views()


def test_a_noisy_dem_is_brought_to_the_terrain_the_frames_see(scene):
    truth, noisy, vs = scene
    ref = refine_heights(noisy, GRID, vs)
    inner = ref.n_views >= 3
    assert inner.mean() > 0.8
    before = np.median(np.abs(noisy - truth)[inner])
    after = np.median(np.abs(ref.height - truth)[inner])
    assert after < 0.5 * before, (before, after)
    # the standard error is of the error's size, not orders off
    err = np.abs(ref.height - truth)[inner & np.isfinite(ref.sigma)]
    sig = ref.sigma[inner & np.isfinite(ref.sigma)]
    assert 0.2 < np.median(err) / np.median(sig) < 5.0
    # the border and the cells too few frames see keep their height, and no standard error
    assert np.array_equal(ref.height[~inner], noisy[~inner])
    assert np.isnan(ref.sigma[~inner]).all()


def test_an_offset_beyond_the_longest_search_is_kept_not_clipped(scene):
    truth, _, vs = scene
    off = (truth + 0.006).astype(np.float32)  # 6 mm: twice the search
    ref = refine_heights(off, GRID, vs, search_m=3e-3, max_search_m=3e-3)
    moved = np.isfinite(ref.sigma)
    assert moved.mean() < 0.2
    assert np.array_equal(ref.height[~moved], off[~moved])
    # searched on outward from the first range's end, it is found
    ok = refine_heights(off, GRID, vs, search_m=3e-3, max_search_m=9e-3)
    inner = ok.n_views >= 3
    assert np.median(np.abs(ok.height - truth)[inner]) < 0.5e-3


def test_fewer_frames_than_min_views_keep_the_dem(scene):
    _, noisy, vs = scene
    ref = refine_heights(noisy, GRID, vs[:2], min_views=3)
    assert np.array_equal(ref.height, noisy) and (ref.n_views <= 2).all()


def test_a_second_pass_raises_a_stone_the_median_flattened(scene):
    truth, _, vs = scene
    import cv2

    # a median of maps whose windows spanned the stone: the truth blurred by 3.5 cells
    flat = cv2.GaussianBlur(truth, (0, 0), 3.5).astype(np.float32)
    shape = flat.shape
    fused = FusedDem(
        flat,
        np.full(shape, 6, np.int32),
        np.full(shape, 0.5e-3, np.float32),
        np.zeros(shape, bool),
        np.zeros(shape, np.int16),
        6,
    )
    one, two = (refine_fused(fused, GRID, vs, passes=p) for p in (1, 2))
    inner = one.n_views >= 3
    top = truth[inner].max()  # the stone's peak
    # the first pass's patches have the flattened shape, the second's the first's sharper one
    assert two.height[inner].max() / top > one.height[inner].max() / top + 0.05
    assert abs(two.height[inner].max() / top - 1.0) < 0.1
    # the second pass's narrower first range: as near the truth, the stone as high
    narrow = refine_fused(fused, GRID, vs, passes=2, later_search_m=1e-3)
    rmse = lambda r: np.sqrt(np.mean((r.height - truth)[inner] ** 2))  # noqa: E731
    assert rmse(narrow) < 1.02 * rmse(two), (rmse(narrow), rmse(two))
    assert abs(narrow.height[inner].max() - two.height[inner].max()) < 0.25e-3
    with pytest.raises(ValueError, match="passes"):
        refine_fused(fused, GRID, vs, passes=0)
    with pytest.raises(ValueError, match="later_search_m"):
        refine_fused(fused, GRID, vs, passes=2, later_search_m=1e-4)


def test_bad_input_is_named():
    good = np.zeros(GRID.shape, np.float32)
    vs = views(n=2, size=64)
    with pytest.raises(ValueError, match="not the grid's"):
        refine_heights(good[:-1], GRID, vs)
    with pytest.raises(ValueError, match="no views"):
        refine_heights(good, GRID, [])
    with pytest.raises(ValueError, match="one 2-D size"):
        refine_heights(
            good, GRID, [vs[0], View(vs[1].image[:10], vs[1].K, vs[1].dist, vs[1].R, vs[1].C)]
        )
    with pytest.raises(ValueError, match="8-bit"):
        refine_heights(
            good, GRID, [vs[0], View(vs[1].image * 1.0, vs[1].K, vs[1].dist, vs[1].R, vs[1].C)]
        )
    with pytest.raises(ValueError, match="radius"):
        refine_heights(good, GRID, vs, radius=0)


def test_precision_weighted_mean():
    from nodes.fusion.refine import Refinement

    h = np.array([[1.0, 1.0, 1.0, np.nan]], np.float32)
    ref = Refinement(
        np.array([[3.0, 3.0, 3.0, 3.0]], np.float32),
        np.full((1, 4), 5, np.int16),
        np.zeros((1, 4), np.float32),
        np.array([[1.0, 1.0, np.nan, 1.0]], np.float32),
    )
    out = precision_weighted(h, np.array([[1.0, np.inf, 1.0, 1.0]]), ref)
    assert out[0, 0] == pytest.approx(2.0)  # equal standard errors: the mean
    assert out[0, 1] == pytest.approx(3.0)  # the median's unknown: the refined height
    assert out[0, 2] == pytest.approx(1.0)  # not refined: the median
    assert np.isnan(out[0, 3])  # no height: none made up
    s = median_sigma(np.array([0.001, 0.001, np.nan]), np.array([4, 1, 4]))
    assert s[0] == pytest.approx(1.4826e-3 * np.sqrt(np.pi / 8)) and np.isinf(s[1:]).all()
