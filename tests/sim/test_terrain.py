"""Terrain models: the features each of the paper's models is made of."""

import numpy as np
import pytest

from nodes.lib import datasets
from sim.terrain import crater_profile, make_terrain

EXT, SEC = (-0.1, -0.1, 1.3, 1.1), (0.0, 0.0, 1.2, 1.0)


def test_fresh_crater_profile():
    d = 0.3
    z = crater_profile(np.array([0.0, 1.0, 3.0, 5.0]), 0.2 * d, 0.04 * d)
    assert z == pytest.approx([-0.06, 0.012, 0.0, 0.0], abs=1e-12)


@pytest.fixture(scope="module", params=[1, 2, 3, 4])
def model(request):
    return request.param, make_terrain(request.param, 4, EXT, SEC, res=0.002)


def test_model_features(model):
    m, t = model
    h = t.height
    xs, ys = t.coords()
    inner = ((xs > 0.15) & (xs < 1.05))[None, :] & ((ys > 0.05) & (ys < 0.95))[:, None]
    outside = ~(((xs > -0.02) & (xs < 1.22))[None, :] & ((ys > -0.02) & (ys < 1.02))[:, None])
    # outside the section the bin is flat raked sand (mm undulations)
    assert np.abs(h[outside]).max() < 0.01
    if m == 1:
        assert np.percentile(np.abs(h[inner]), 99) < 0.008 and not t.landing_sites
    if m == 2:
        assert len(t.landing_sites) == 2 and h[inner].min() < -0.01
        a, b = t.landing_sites
        assert np.hypot(a.cx - b.cx, a.cy - b.cy) < a.a + b.a + 0.35  # close together
    if m == 3:
        assert h.min() < -0.06 and len(t.landing_sites) == 1  # a large bowl
    if m == 4:
        plateau = h[:, (xs > 0.75) & (xs < 0.95)]
        plane = h[:, (xs > 0.15) & (xs < 0.4)]
        assert np.median(plateau) - np.median(plane) > 0.08
        assert len(t.landing_sites) == 2
        assert sorted(s.height > 0.05 for s in t.landing_sites) == [False, True]


def test_model5_follows_the_given_dem():
    from nodes.lib.geotiff import read_raster

    t = make_terrain(5, 1, EXT, SEC, res=0.002)
    dem = read_raster(datasets.KEPLER, scale=0.5)
    # Kepler's deep floor is in the middle of the file: the bin is lowest near its middle
    xs, ys = t.coords()
    i, j = np.unravel_index(np.argmin(t.height), t.height.shape)
    assert 0.2 < xs[j] < 1.0 and 0.2 < ys[i] < 0.8
    assert np.ptp(t.height) > 0.1
    assert np.isfinite(dem.data).any()
