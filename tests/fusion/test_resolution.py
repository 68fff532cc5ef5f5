"""The resolution measure of issue #14 on the simulation's truth: the transfer curve finds a
known blur and a known shift, noise does not count as relief, features.json is what the
terrain generator placed, and the per-feature figures see a stone smoothed away."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy import ndimage

from nodes.fusion.metrics import (
    feature_figures,
    feature_relief,
    half_transfer_mm,
    transfer_at,
    transfer_curve,
)
from nodes.lib.geotiff import Raster, read_raster, write_raster
from sim.scenario import Scenario


@pytest.fixture(scope="module")
def sc4():
    """Model 4 (stones on a ridge and scattered, craters), small scale."""
    return Scenario(model=4, seed=3, scale="small")


@pytest.fixture(scope="module")
def sc2():
    """Model 2 (many small craters), small scale."""
    return Scenario(model=2, seed=3, scale="small")


def _blur(z: np.ndarray, sigma: float) -> np.ndarray:
    ok = np.isfinite(z)
    b = ndimage.gaussian_filter(np.where(ok, z, np.nanmean(z)), sigma, mode="reflect")
    return np.where(ok, b, np.nan)


def test_the_truth_keeps_all_of_itself(sc4):
    t = sc4.truth_dem()
    c = transfer_curve(t, t, sc4.plan.dem_grid.res)
    assert np.allclose(c["transfer"], 1.0, atol=1e-9)
    assert np.allclose(c["error_rms"], 0.0, atol=1e-12)
    # nothing lost: half kept down to the shortest ring, next to the Nyquist 6 mm
    assert half_transfer_mm(c) == pytest.approx(c["wavelength_mm"][-1])
    assert c["wavelength_mm"][-1] < 7.0


@pytest.mark.parametrize("sigma_cells", [1.0, 2.0])
def test_the_measure_finds_a_known_gaussian_blur(sc4, sigma_cells):
    t = sc4.truth_dem()
    res = sc4.plan.dem_grid.res
    c = transfer_curve(_blur(t, sigma_cells), t, res)
    lam = np.array(c["wavelength_mm"]) * 1e-3
    expected = np.exp(-2 * np.pi**2 * (sigma_cells * res) ** 2 / lam**2)
    H = np.array(c["transfer"])
    assert np.abs(H - expected)[lam > 3 * res].max() < 0.02
    # H = 1/2 at pi s sqrt(2 / ln 2): 16.0 mm for one 3 mm cell
    half = math.pi * sigma_cells * res * math.sqrt(2 / math.log(2)) * 1e3
    assert half_transfer_mm(c) == pytest.approx(half, rel=0.03)


def test_a_dem_out_of_place_is_not_kept(sc2):
    """Relief one cell off its place is kept as the ring mean of cos(2 pi s / wavelength),
    J0(2 pi s / wavelength) when the relief has no direction (model 2: craters; the finite
    window and a few large craters on its taper leave a few per cent either way)."""
    from scipy.special import j0

    t = sc2.truth_dem()
    res = sc2.plan.dem_grid.res
    for axis in (0, 1):
        c = transfer_curve(np.roll(t, 1, axis=axis), t, res)
        lam = np.array(c["wavelength_mm"]) * 1e-3
        expected = np.abs(j0(2 * np.pi * res / lam))
        sel = lam > 5 * res
        assert np.abs(np.array(c["transfer"]) - expected)[sel].max() < 0.1
        # J0 = 1/2 at 2 pi s / wavelength = 1.52: half kept down to 4.1 cells
        assert half_transfer_mm(c) == pytest.approx(2 * np.pi / 1.521 * res * 1e3, rel=0.1)


def test_noise_does_not_count_as_relief(sc2):
    t = sc2.truth_dem()
    res = sc2.plan.dem_grid.res
    noisy = t + np.random.default_rng(0).normal(0, 0.5e-3, t.shape)
    c = transfer_curve(noisy, t, res)
    lam = np.array(c["wavelength_mm"])
    H, tr, dr, er = (np.array(c[k]) for k in ("transfer", "truth_rms", "dem_rms", "error_rms"))
    # where the truth has more relief than the noise, the noise averages out of the cross
    # spectrum ...
    relief = er < 0.3 * tr
    assert relief.sum() >= 5 and np.abs(H - 1)[relief].max() < 0.1
    # ... while it adds power: a ratio of powers would call the noise relief
    noise = er > 2 * tr
    assert noise.sum() >= 3 and (dr[noise] > 1.5 * tr[noise]).all()
    e = transfer_at(c, [10.0, 1e5])
    assert e[0] == pytest.approx(np.interp(np.log(10.0), np.log(lam[::-1]), H[::-1]))
    assert math.isnan(e[1])


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="same grid"):
        transfer_curve(np.zeros((64, 64)), np.zeros((64, 60)), 0.003)
    with pytest.raises(ValueError, match="no valid cell"):
        transfer_curve(np.zeros((64, 64)), np.full((64, 64), np.nan), 0.003)
    with pytest.raises(ValueError, match=">= 32 cells"):
        transfer_curve(np.zeros((20, 20)), np.zeros((20, 20)), 0.003)


@pytest.mark.parametrize("model", [1, 2, 3, 4, 5])
def test_features_json_lists_what_the_generator_placed(model, tmp_path):
    sc = Scenario(model=model, seed=3, scale="small")
    sc.write_truth(tmp_path)
    doc = json.loads((tmp_path / "truth" / "features.json").read_text())
    feats = doc["features"]
    assert doc["frame"] == "bin" and feats == json.loads(json.dumps(sc.terrain.features))
    kinds = {(f["kind"], f["group"]) for f in feats}
    expect = {
        1: set(),  # a stone per square metre: the small patch may have none
        2: {("stone", "scattered"), ("crater", "scattered")},
        3: {("crater", "bowl"), ("stone", "scattered")},
        4: {("stone", "ridge"), ("crater", "plateau")},
        5: {("stone", "scattered"), ("crater", "scattered")},
    }[model]
    assert expect <= kinds
    if model == 1:
        assert kinds <= {("stone", "scattered")}
    t = sc.terrain
    xs, ys = t.coords()
    for f in feats:
        assert f["kind"] in ("stone", "crater")
        x, y = f["centre"]
        assert xs[0] <= x <= xs[-1] and ys[0] <= y <= ys[-1]
        # flatten_site's 0.15 m band, laid last, may level what is near a landing site
        near_site = any(
            s.rho(np.array(x), np.array(y)) < 1 + 0.2 / min(s.a, s.b) for s in t.landing_sites
        )
        if f["kind"] == "stone":
            a, b = f["semi_axes"]
            assert f["size"] == pytest.approx(2 * a) and 0 < b <= a
            # the stone's top stands at base + height in the terrain grid
            near = (np.abs(xs - x) <= a)[None, :] & (np.abs(ys - y) <= a)[:, None]
            assert near_site or t.height[near].max() >= f["base"] + f["height"] - 1e-3
        else:
            assert f["depth"] == pytest.approx(0.2 * f["diameter"])
            assert f["rim"] in (
                pytest.approx(0.04 * f["diameter"]),
                pytest.approx(0.05 * f["diameter"]),
            )


def test_feature_relief_in_the_truth_is_the_placed_one(sc2):
    """On the truth raster the measure finds the generator's stone heights and crater depths
    (the scattered ones, on their own ground; model 1 at the medium scale has six stones)."""
    for sc, kind in ((Scenario(model=1, seed=3, scale="medium"), "stone"), (sc2, "crater")):
        g = sc.plan.dem_grid
        t = sc.truth_dem()
        xc = g.x0 + (np.arange(t.shape[1]) + 0.5) * g.res
        yc = (g.y_top - (np.arange(t.shape[0]) + 0.5) * g.res)[::-1]
        r = []
        for f in sc.terrain.features:
            size = f.get("diameter", f.get("size"))
            if f["kind"] == kind and f["group"] == "scattered" and size >= 0.02:
                rel = feature_relief(t[::-1], f, xc, yc, g.res)
                if math.isfinite(rel):
                    r.append(rel / (f["depth"] if kind == "crater" else f["height"]))
        assert len(r) >= 6, (kind, r)
        assert 0.9 < np.median(r) < 1.1, (kind, sorted(r))


def test_feature_figures_see_stones_and_craters_smoothed_away(sc2, sc4):
    for sc in (sc2, sc4):
        g = sc.plan.dem_grid
        t = sc.truth_dem()
        feats = sc.terrain.features
        same = feature_figures(t, t, g.x0, g.y_top, g.res, feats)
        assert same["n_stones"] + same["n_craters"] >= 10
        blurred = feature_figures(_blur(t, 2.0), t, g.x0, g.y_top, g.res, feats)
        for kind, key in (
            ("stone", "stone_height_ratio_median"),
            ("crater", "crater_depth_ratio_median"),
        ):
            if same[f"n_{kind}s"] >= 3:
                assert same[key] == pytest.approx(1.0)
                assert 0.2 < blurred[key] < 0.9, (key, blurred[key])
    # a 12 mm Gaussian levels the smallest stones of model 4 below half their height
    g = sc4.plan.dem_grid
    t = sc4.truth_dem()
    flat = feature_figures(_blur(t, 4.0), t, g.x0, g.y_top, g.res, sc4.terrain.features)
    assert flat["stone_recall"] < 1.0
    small = [f for f in flat["features"] if f["kind"] == "stone" and f["size"] < 0.03]
    assert small and np.median([f["ratio"] for f in small]) < 0.6


def test_the_report_has_the_resolution_and_its_plot(sc2, tmp_path):
    """build_report on a run folder whose final DEM is the truth blurred by one cell."""
    from nodes.report.build import build_report

    sc2.write_truth(tmp_path)
    truth = read_raster(tmp_path / "truth" / "height.tif")
    (tmp_path / "dem").mkdir()
    for stem, sigma in (("pel_dem", 1.0), ("pel_dem_preview", 3.0)):
        write_raster(
            tmp_path / "dem" / f"{stem}.tif",
            Raster(
                _blur(truth.data, sigma).astype(np.float32), truth.x0, truth.y_top, truth.res, "bin"
            ),
        )
    rep = build_report(tmp_path)
    r = json.loads((tmp_path / "report.json").read_text())["resolution"]
    assert r["half_transfer_mm"] == pytest.approx(16.0, rel=0.05)
    assert r["preview"]["half_transfer_mm"] == pytest.approx(48.0, rel=0.05)
    assert r["keeps"]["42.5"] == pytest.approx(math.exp(-2 * math.pi**2 * 9 / 42.5**2), abs=0.02)
    assert 0.3 < r["crater_depth_ratio_median"] < 1.0 and r["n_craters"] >= 5
    rows = json.loads((tmp_path / r["features_file"]).read_text())["features"]
    assert len(rows) == r["n_craters"] + r["n_stones"]
    assert (tmp_path / rep["pictures"]["DEM resolution"]).stat().st_size > 10_000
    assert "resolution" in (tmp_path / "report.html").read_text()
