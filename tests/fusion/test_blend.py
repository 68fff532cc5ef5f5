"""The inclusion: eq. 3-5 blending, placement in the lunar CRS, tiles and index."""

import json

import numpy as np
import pytest

from nodes.fusion import blend as B
from nodes.fusion import synthetic as S
from nodes.fusion.dem import DemGrid
from nodes.fusion.metrics import inclusion_metrics, normal_angle_deg, plane_gradient
from nodes.lib import datasets
from nodes.lib.geotiff import read_raster, write_raster

LAT, LON = -89.4427, -137.3979
CRS = "IAU_2015:30135"
SMALL = dict(blend_size_m=1000.0, a_margin_m=50.0, a_taper_m=200.0, taper_m=15.0)


@pytest.fixture(scope="module")
def site_dem():
    grid = DemGrid(0.0, 1.5, 0.003, 500, 667)  # 2 m x 1.5 m bin -> 200 m x 150 m
    terrain = S.Terrain.random(2.0, 1.5, seed=4)
    return grid.raster(S.truth_raster(terrain, grid))


@pytest.fixture(scope="module")
def base():
    xy = B.site_xy(CRS, LAT, LON)
    return S.synthetic_base(xy, size_m=5000.0, res=10.0, n_craters=0, noise_m=1.0, seed=3)


@pytest.fixture(scope="module")
def inclusion(site_dem, base):
    return B.include_site(site_dem, base, LAT, LON, 25.0, **SMALL)


def test_kernel_matches_reference():
    rng = np.random.default_rng(0)
    u = rng.normal(size=(40, 50))
    r, c = np.mgrid[0:40, 0:50]
    a = B.cosine_ramp(np.hypot(r - 20, c - 25), 5.0, 12.0)
    un, snaps = B.anisotropic_diffusion(u, a, k=1.5, n=30, tau=0.2, snapshots=(10,))
    np.testing.assert_allclose(un, B.diffusion_reference(u, a, 1.5, 30, 0.2), atol=1e-12)
    np.testing.assert_allclose(snaps[10], B.diffusion_reference(u, a, 1.5, 10, 0.2), atol=1e-12)
    assert np.array_equal(un[a == 0], u[a == 0]) or np.abs(un - u)[a == 0].max() < 1e-3


def test_tau_is_checked_against_the_stencil():
    r, c = np.mgrid[0:40, 0:40]
    a = B.cosine_ramp(np.hypot(r - 20, c - 20), 4.0, 8.0)
    assert B.check_tau(a, 2.0, 0.25) == pytest.approx(0.25)
    with pytest.raises(B.BlendError, match="diffusion"):
        B.check_tau(a, 2.0, 0.3)
    sharp = (np.hypot(r - 20, c - 20) < 8).astype(float)  # a step: no diffusion outside it
    with pytest.raises(B.BlendError, match="transport"):
        B.check_tau(sharp, 0.0, 0.2)
    # an unstable tau really blows up; the checked one does not
    u = np.random.default_rng(1).normal(size=(40, 40))
    ones = np.ones((40, 40))
    assert np.abs(B.diffusion_reference(u, ones, 2, 200, 0.3)).max() > 1e3
    assert np.abs(B.anisotropic_diffusion(u, ones, 2, 200, 0.25)[0]).max() < 5


def test_blend_targets(inclusion):
    m = inclusion_metrics(inclusion)
    assert m["slope_base_deg"] > 1.5  # the base is sloped ...
    assert m["slope_error_deg"] <= 0.1  # ... and keeps its slope
    assert m["slope_blend_error_deg"] <= 0.1
    assert m["noise_reduction"] >= 0.9
    assert m["detail_error"] < 1e-3  # w - u_n == v - mean(v), float32
    assert m["border_step"] <= m["base_relief"]


def test_pure_eq3_to_5_keep_the_large_scale_slope(site_dem, base):
    # without keep_plane (the paper's equations alone): the base is a 2 deg x 1 deg plane
    # + 1 m white noise; over a 200 m site that noise moves the base's own fitted plane by
    # ~0.1 deg, so the slope kept is checked against the plane the base was made of
    inc = B.include_site(site_dem, base, LAT, LON, 25.0, keep_plane=False, **SMALL)
    foot = inc.mask_coarse.data > 0
    g = plane_gradient(inc.u_n.data.astype(float), foot, inc.u_n.res)
    true_g = np.array([np.tan(np.radians(2.0)), np.tan(np.radians(1.0))])
    assert normal_angle_deg(g, true_g) <= 0.1
    m = inclusion_metrics(inc)
    assert m["noise_reduction"] >= 0.9 and m["border_step"] <= m["base_relief"]


def test_site_is_scaled_and_placed(site_dem, base):
    inc = B.include_site(site_dem, base, LAT, LON, 90.0, **SMALL)
    assert inc.site.res == pytest.approx(0.3)
    # heading 90: bin +x points south, so the 200 m bin length runs along the rows
    ok = np.isfinite(inc.site.data)
    rows, cols = np.nonzero(ok)
    assert (rows.max() - rows.min() + 1) * 0.3 == pytest.approx(200.0, abs=1.0)
    assert (cols.max() - cols.min() + 1) * 0.3 == pytest.approx(150.0, abs=1.0)
    # bin corner (x max, y max) -> east offset +75 m (y north->east), north offset -100 m
    v = inc.site_v.data
    xs, ys, _ = inc.centre
    d = site_dem.data
    X = inc.site.x0 + (cols + 0.5) * 0.3
    Y = inc.site.y_top - (rows + 0.5) * 0.3
    k = np.argmax(v[ok])
    r_bin, c_bin = np.unravel_index(np.nanargmax(d), d.shape)
    bx, by = (c_bin + 0.5) * 0.003, 1.5 - (r_bin + 0.5) * 0.003
    ex, ey = xs + 100 * (by - 0.75), ys - 100 * (bx - 1.0)
    assert np.hypot(X[k] - ex, Y[k] - ey) < 1.0
    assert v[ok].max() == pytest.approx(100 * np.nanmax(d), rel=1e-2)


def test_tiles_and_index(tmp_path, inclusion, base):
    coarse = S.synthetic_base(B.site_xy(CRS, LAT, LON), size_m=20000.0, res=100.0, seed=9)
    idx_path = B.write_tiles(tmp_path, inclusion, base, radius_m=2500.0, global_dem=coarse)
    idx = json.loads(idx_path.read_text())
    assert idx["crs"] == CRS and idx["radius_m"] == 1737400.0
    assert idx["site"]["lat"] == LAT and idx["site"]["heading_deg"] == 25.0
    prios = sorted(t["priority"] for t in idx["tiles"])
    assert prios.count(2) == 1 and prios.count(0) == 1 and prios.count(1) >= 4
    rasters = {}
    for t in idx["tiles"]:
        r = read_raster(tmp_path / t["path"])
        rasters[t["name"]] = r
        assert r.crs == CRS  # the IAU code survives the read
        assert list(r.shape) == t["shape"] and r.res == pytest.approx(t["resolution"])
        np.testing.assert_allclose(r.bounds, t["bounds"])
    base_tiles = [t for t in idx["tiles"] if t["priority"] == 1]
    for t in base_tiles:
        assert t["resolution"] == base.res
        assert t["bounds"][2] - t["bounds"][0] <= 2000.0 + 1e-6
        # one grid for the mosaic: integer cell offsets from the base's corner
        off = (np.array(t["bounds"][::2][:1] + [t["bounds"][3]]) - [base.x0, base.y_top]) / base.res
        np.testing.assert_allclose(off, np.round(off), atol=1e-6)
    # the tiles under the site carry the blend exactly; far ones the base as it was
    bl = inclusion.blend
    xs, ys = idx["site"]["x"], idx["site"]["y"]
    under = [
        rasters[t["name"]]
        for t in base_tiles
        if t["bounds"][0] <= xs < t["bounds"][2] and t["bounds"][1] <= ys < t["bounds"][3]
    ]
    assert len(under) == 1
    u = under[0]
    c = int((xs - u.x0) / u.res)
    r = int((u.y_top - ys) / u.res)
    cb = int(round((u.x0 - bl.x0) / bl.res)) + c
    rb = int(round((bl.y_top - u.y_top) / bl.res)) + r
    assert (
        u.data[r, c]
        == bl.data[rb, cb]
        != base.data[int((base.y_top - ys) / base.res), int((xs - base.x0) / base.res)]
    )
    site = next(t for t in idx["tiles"] if t["name"] == "site")
    assert site["resolution"] == pytest.approx(0.3)
    b = site["bounds"]
    assert b[0] < xs < b[2] and b[1] < ys < b[3]


def test_real_base_file_and_site_outside(tmp_path, site_dem):
    kepler = read_raster(datasets.KEPLER, scale=0.5)
    assert np.nanmin(kepler.data) < -2500  # half metres read as metres
    with pytest.raises(B.BlendError, match="cannot be projected"):
        B.include_site(site_dem, kepler, LAT, LON, **SMALL)  # the pole is not in Kepler
    with pytest.raises(B.BlendError, match="leaves the base"):
        B.include_site(site_dem, kepler, 0.0, -38.0, **SMALL)  # projectable, but outside
    inc = B.include_site(site_dem, kepler, 8.3, -38.3, 0.0, **SMALL)
    assert inc.blend.res == pytest.approx(kepler.res / 5)  # 47.68 m base resampled
    m = inclusion_metrics(inc)
    assert m["detail_error"] < 1e-2 and m["border_step"] <= m["base_relief"]
    # its CRS is a WKT without authority code; written and read back intact
    path = write_raster(tmp_path / "s.tif", inc.site)
    assert "Orthographic" in read_raster(path).crs


def test_bad_blend_inputs(site_dem, base):
    with pytest.raises(B.BlendError, match="unknown blend parameters"):
        B.include_site(site_dem, base, LAT, LON, bogus=1)
    with pytest.raises(B.BlendError, match="bin frame"):
        B.include_site(site_dem, site_dem, LAT, LON)
    with pytest.raises(B.BlendError, match="too small for the site"):
        B.include_site(site_dem, base, LAT, LON, blend_size_m=600.0)
    with pytest.raises(B.BlendError, match="latitude"):
        B.include_site(site_dem, base, -95.0, LON)


def test_sim_lunar_base_targets(site_dem):
    lunar = pytest.importorskip("sim.lunar")
    base = lunar.make_base_dem(LAT, LON, size_m=4000.0)  # craters, roughness, defects
    inc = B.include_site(site_dem, base, LAT, LON, 0.0, **SMALL)
    m = inclusion_metrics(inc)
    assert m["slope_error_deg"] <= 0.1 and m["slope_blend_error_deg"] <= 0.1
    assert m["noise_reduction"] >= 0.9
    assert m["detail_error"] < 1e-3
    assert m["border_step"] <= m["base_relief"]
