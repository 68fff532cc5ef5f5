"""The 3 mm DEM: exact median, hole fill, accuracy against a synthetic truth."""

import numpy as np
import pytest

from nodes.fusion import synthetic as S
from nodes.fusion.dem import (
    DemGrid,
    FusionError,
    MedianAccumulator,
    enclosed_holes,
    fill_holes,
    ortho_heights,
)
from nodes.fusion.metrics import dem_metrics

BX, BY = 0.45, 0.36
GRID = DemGrid(0.0, BY, 0.003, 120, 150)


def fuse(views, terrain, sigma=0.0005, outliers=0.01, pose_views=None, invalid=0.0):
    acc = MedianAccumulator(GRID)
    for i, v in enumerate(views):
        d = S.corrupt(S.true_depth(terrain, v), sigma, outliers, seed=i, invalid_fraction=invalid)
        pv = (pose_views or views)[i]
        acc.add_window(*ortho_heights(d, pv.K, pv.R, pv.C, GRID))
    return acc.fused()


@pytest.fixture(scope="module")
def scene():
    terrain = S.Terrain.random(BX, BY, seed=1)
    views = S.beam_views(BX, BY, 110, 90, 500.0, 1.5)
    return terrain, views, S.truth_raster(terrain, GRID)


def test_median_is_exact_with_even_and_odd_counts():
    grid = DemGrid(0, 1, 1.0, 3, 4)
    rng = np.random.default_rng(0)
    acc = MedianAccumulator(grid)
    stacks = [rng.normal(size=(3, 4)).astype(np.float32) for _ in range(5)]
    for k, s in enumerate(stacks):
        w = s.copy()
        if k >= 3:
            w[0, :2] = np.nan  # cells (0,0), (0,1) get 3 heights, others 5
        if k == 4:
            w[2, 3] = np.nan  # 4 heights: the mean of the two middle ones
        acc.add_window(0, 0, w)
    med, mad, count = acc.reduce()
    st = np.stack(stacks)
    st[3:, 0, :2] = np.nan
    st[4, 2, 3] = np.nan
    np.testing.assert_allclose(med, np.nanmedian(st, axis=0), rtol=0, atol=1e-7)
    np.testing.assert_allclose(mad, np.nanmedian(np.abs(st - np.nanmedian(st, 0)), 0), atol=1e-7)
    assert count[0, 0] == 3 and count[2, 3] == 4 and count[1, 1] == 5


def test_fused_dem_meets_the_accuracy_targets(scene):
    terrain, views, truth = scene
    fused = fuse(views, terrain, invalid=0.02)
    usable = np.zeros(GRID.shape, bool)
    usable[10:-10, 10:-10] = True
    m = dem_metrics(fused.height, truth, usable, fused.filled, fused.edges, GRID.res)
    assert m["coverage"] == 1.0
    assert m["filled_fraction"] <= 0.02
    assert m["rmse"] <= 1.5e-3 and m["rmse_plane"] <= 1.5e-3
    assert m["median_abs_plane"] <= 0.5e-3
    assert m["seam_ratio"] <= 1.2
    # 1 % outliers of +-5 cm would show in a mean: the median removed them
    assert m["max_abs_plane"] < 0.01
    assert np.median(fused.count[usable]) >= 3


def test_preview_from_perturbed_poses_is_clearly_worse(scene):
    terrain, views, truth = scene
    nominal = S.beam_views(BX, BY, 110, 90, 500.0, 1.5, seed=5, rot_sigma=np.radians(0.3))
    final = dem_metrics(fuse(views, terrain).height, truth)
    preview = dem_metrics(fuse(views, terrain, pose_views=nominal).height, truth)
    assert preview["rmse_plane"] > 2 * final["rmse_plane"]


def test_tilted_plane_is_reproduced_exactly():
    terrain = S.Terrain(0.02, (0.05, -0.03))
    views = S.beam_views(BX, BY, 110, 90, 500.0, 1.5)
    fused = fuse(views, terrain, sigma=0.0, outliers=0.0)
    truth = S.truth_raster(terrain, GRID)
    ok = ~fused.filled
    assert np.abs(fused.height - truth)[ok].max() < 2e-6  # linear interpolation is exact


def test_membrane_fill_is_harmonic():
    r, c = np.mgrid[0:60, 0:80].astype(float)
    plane = 0.01 * r - 0.02 * c + 1.0
    holey = plane.copy()
    holey[10:30, 20:50] = np.nan  # interior hole
    holey[:, :5] = np.nan  # gap at the grid edge (Neumann side)
    holey[45:50, 60:62] = np.nan
    filled = fill_holes(holey)
    np.testing.assert_allclose(filled[10:30, 20:50], plane[10:30, 20:50], atol=1e-5)
    assert np.isfinite(filled).all()
    # a bowl: the fill stays within the boundary values (maximum principle), no overshoot
    bowl = (r - 30) ** 2 + (c - 40) ** 2
    b = bowl.copy()
    b[20:40, 30:50] = np.nan
    f = fill_holes(b)[20:40, 30:50]
    edge = np.concatenate([bowl[19, 30:50], bowl[40, 30:50], bowl[20:40, 29], bowl[20:40, 50]])
    assert f.min() >= edge.min() - 1e-3 and f.max() <= edge.max() + 1e-3


def test_a_growing_pass_fills_only_the_holes_data_surrounds(scene):
    """A scan part done: the terrain not yet seen (connected to the grid's edge) stays NaN,
    a hole inside the part seen is filled as the whole fill fills it."""
    _, _, truth = scene
    seen = np.array(truth, np.float32)
    seen[:, 90:] = np.nan  # not scanned yet
    seen[40:60, 30:50] = np.nan  # a hole in what was seen
    acc = MedianAccumulator(GRID)
    acc.add_window(0, 0, seen)
    whole, growing = acc.fused(), acc.fused(enclosed_only=True)
    unknown = ~np.isfinite(seen)
    inner = np.zeros_like(unknown)
    inner[40:60, 30:50] = True
    assert (enclosed_holes(unknown) == inner).all()
    assert np.isnan(growing.height[:, 90:]).all() and np.isfinite(growing.height[:, :90]).all()
    assert (growing.filled == inner).all() and (whole.filled == unknown).all()
    assert np.isfinite(whole.height).all()
    np.testing.assert_array_equal(growing.height[~unknown], whole.height[~unknown])
    # a hole's membrane has only known cells around it: the same as in the whole fill
    np.testing.assert_allclose(growing.height[inner], whole.height[inner], atol=1e-6)


def test_a_hole_beyond_the_lu_is_filled_by_multigrid_to_the_same_membrane(monkeypatch):
    """Holes of more unknowns than the LU takes are solved by pyamg: the same membrane."""
    import nodes.fusion.dem as D

    rng = np.random.default_rng(4)
    h = np.cumsum(rng.normal(size=(200, 240)), axis=0) * 1e-3
    h[:, 120:] = np.nan  # a strip never seen, at the grid's edge
    h[rng.random(h.shape) < 0.02] = np.nan
    exact = fill_holes(h)
    monkeypatch.setattr(D, "LU_MAX_CELLS", 1000)
    amg = fill_holes(h)
    assert np.isfinite(amg).all()
    np.testing.assert_allclose(amg, exact, atol=1e-6)


def test_fill_where_leaves_the_other_nan_cells_insulating():
    r, c = np.mgrid[0:30, 0:40].astype(float)
    plane = 0.01 * r - 0.02 * c
    h = plane.copy()
    h[10:15, 10:15] = np.nan  # a hole to fill
    h[:, 30:] = np.nan  # a gap left open, touching the hole's column band nowhere
    h[12, 15:30] = np.nan  # a channel from the hole to the gap: filled only where asked
    where = np.zeros(h.shape, bool)
    where[10:15, 10:16] = True
    f = fill_holes(h, where)
    assert np.isfinite(f[10:15, 10:16]).all() and np.isnan(f[12, 16:30]).all()
    assert np.isnan(f[:, 30:]).all()
    np.testing.assert_allclose(f[10:15, 10:15], plane[10:15, 10:15], atol=0.02)
    with pytest.raises(FusionError, match="shape"):
        fill_holes(h, where[:5])


def test_bad_inputs_are_named():
    v = S.beam_views(BX, BY, 20, 16, 500.0, 1.5)[0]
    d = np.ones((16, 20), np.float32)
    with pytest.raises(FusionError, match="rotation"):
        ortho_heights(d, v.K, 2 * v.R, v.C, GRID)
    with pytest.raises(FusionError, match="valid"):
        ortho_heights(d, v.K, v.R, v.C, GRID, valid=np.ones((3, 3), bool))
    with pytest.raises(FusionError, match="2-D"):
        ortho_heights(np.ones(5), v.K, v.R, v.C, GRID)
    with pytest.raises(FusionError, match="no valid cell"):
        fill_holes(np.full((3, 3), np.nan))
    with pytest.raises(FusionError, match="res"):
        DemGrid.from_dict({"rows": 3, "cols": 3})


def test_grid_from_plan_dict_forms():
    a = DemGrid.from_dict({"x0": 0.0, "y_top": 5.1, "res": 0.003, "cols": 2000, "rows": 1700})
    b = DemGrid.from_dict({"xmin": 0.0, "ymin": 0.0, "xmax": 6.0, "ymax": 5.1, "res": 0.003})
    assert a == b == DemGrid(0.0, 5.1, 0.003, 1700, 2000)


def test_occlusion_edges_are_not_bridged():
    # a 4 cm step: the triangles across it are occlusion, not a slope; no cell in the
    # step's shadow gets an in-between height
    terrain = S.Terrain(0.0)
    grid = DemGrid(0.0, BY, 0.003, 120, 150)
    v = S.beam_views(BX, BY, 110, 90, 500.0, 1.5)[0]
    d = S.true_depth(terrain, v)
    d[:, 55:] -= 0.04  # right half of the image 4 cm nearer: a raised block
    r0, c0, win = ortho_heights(d, v.K, v.R, v.C, grid)
    h = win[np.isfinite(win)]
    assert np.all((np.abs(h) < 1e-4) | (np.abs(h - 0.04) < 1e-3))
    # a coarse depth map (2 cells a pixel) is still rasterized, without holes between pixels
    coarse = S.beam_views(BX, BY, 40, 30, 250.0, 1.5)[0]
    r0, c0, win = ortho_heights(S.true_depth(terrain, coarse), coarse.K, coarse.R, coarse.C, grid)
    assert np.isfinite(win[5:-5, 5:-5]).all()


def test_clipped_mean_leaves_out_the_inconsistent_views():
    grid = DemGrid(0, 1, 1.0, 1, 2)
    acc = MedianAccumulator(grid)
    good = np.repeat(np.linspace(-1e-3, 1e-3, 9, dtype=np.float32)[:, None], 2, axis=1)
    for k in range(9):
        acc.add_window(0, 0, good[k : k + 1])
    for _ in range(3):  # three views of a hidden surface, 2 cm above
        acc.add_window(0, 0, np.array([[0.02, np.nan]], np.float32))
    med, _, _ = acc.reduce()
    est, _, count = acc.reduce(clip=3.0)
    assert count.tolist() == [[12, 9]]
    np.testing.assert_allclose(est[0], good.mean(axis=0), atol=1e-6)  # the outliers left out
    assert abs(med[0, 0] - est[0, 0]) > 1e-5  # the median moved by them, the mean not
