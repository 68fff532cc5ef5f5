"""Base lunar DEMs: projection maths, layers, the real Kepler file."""

import numpy as np
import pytest
from scipy import ndimage

from nodes.lib.geotiff import Raster, read_raster, write_raster
from sim import lunar


def test_polar_stereographic_matches_proj_and_round_trips():
    lat = np.array([-89.4427, -88.0, -85.0, -80.0])
    lon = np.array([-137.3979, 0.0, 45.0, 170.0])
    x, y = lunar.latlon_to_xy(lat, lon)
    xc, yc = lunar.polar_stereographic_xy(lat, lon)
    assert np.allclose(x, xc, atol=1e-4) and np.allclose(y, yc, atol=1e-4)
    la, lo = lunar.xy_to_latlon(x, y)
    assert np.allclose(la, lat, atol=1e-9) and np.allclose(lo, lon, atol=1e-9)
    # the paper's site is 16.9 km from the pole
    assert np.hypot(x[0], y[0]) == pytest.approx(16899, abs=2)


def test_base_dem_is_a_10m_layer_on_the_coarse_one(tmp_path):
    g = lunar.make_global_dem(size_m=30000.0, res=100.0, seed=3)
    b = lunar.make_base_dem(size_m=4000.0, seed=3, coarse=g)
    assert b.crs == "IAU_2015:30135" and b.res == 10.0 and b.shape == (400, 400)
    # centred on the site
    x, y = lunar.latlon_to_xy(lunar.SITE_LAT, lunar.SITE_LON)
    xmin, ymin, xmax, ymax = b.bounds
    assert abs((xmin + xmax) / 2 - x) < 10 and abs((ymin + ymax) / 2 - y) < 10
    # long wavelengths agree with the coarse layer beneath (no seams between the layers)
    xs, ys = b.cell_centres()
    gc = (xs - g.x0) / g.res - 0.5
    gr = (g.y_top - ys) / g.res - 0.5
    under = ndimage.map_coordinates(g.data, np.meshgrid(gr, gc, indexing="ij"), order=1)
    diff = ndimage.uniform_filter(b.data - under, 100)[50:-50, 50:-50]
    assert np.abs(diff - diff.mean()).max() < 40.0
    # but it has 10 m detail: craters and roughness the coarse layer lacks
    hp = b.data - ndimage.gaussian_filter(b.data, 5)
    assert hp.std() > 1.0
    p = lunar.write_dem(b, tmp_path / "base.tif")
    back = read_raster(p)
    assert back.crs == "IAU_2015:30135" and np.allclose(back.data, b.data)


def test_default_base_dem_covers_20km():
    x0, y_top, shape = lunar._grid_for(
        lunar.SITE_LAT, lunar.SITE_LON, 20480.0, 10.0, lunar.POLAR_CRS
    )
    assert shape[0] * 10.0 >= 20000 and shape[1] * 10.0 >= 20000


def test_crater_diameters_follow_the_power_law():
    from sim.terrain import power_law_diameters

    d = power_law_diameters(np.random.default_rng(0), 200000, 20.0, 2000.0)
    # cumulative N(>D) ~ D^-2: ten times the diameter, a hundredth of the count
    n20, n200 = (d > 20.0).sum(), (d > 200.0).sum()
    assert n20 / n200 == pytest.approx(100, rel=0.1)


def test_kepler_file_as_a_base():
    k = lunar.read_base(res=100.0)
    assert k.res == 100.0
    # Kepler is about 2.6 km deep below its rim (heights in half metres in the file)
    assert 2000 < np.nanmax(k.data) - np.nanmin(k.data) < 4000
    assert "Orthographic" in k.crs or "ortho" in k.crs.lower()


def test_a_cached_site_is_made_once_and_copied_byte_for_byte(tmp_path, monkeypatch):
    from nodes.lib.run_folder import RunFolder
    from sim import site

    made = []

    def small_site(run, lat, lon, crs):  # the real one takes seconds: the cache's logic here
        made.append(run.root)
        z = np.full((8, 8), lat + lon, np.float32)
        write_raster(run.site_global, Raster(z, 0.0, 80.0, 10.0, crs))
        write_raster(run.site_base, Raster(z + 1, 0.0, 80.0, 10.0, crs))

    monkeypatch.setattr(site, "write_site", small_site)
    cache = tmp_path / "cache"
    (cache / "site_unfinished.part1").mkdir(parents=True)  # a process killed while making one
    a, b, c = (RunFolder(tmp_path / n) for n in "abc")
    site.cached_site(a, -89.4, -137.4, "IAU_2015:30135", cache)
    site.cached_site(b, -89.4, -137.4, "IAU_2015:30135", cache)
    assert len(made) == 1
    for f in ("site_global", "site_base"):
        assert getattr(a, f).read_bytes() == getattr(b, f).read_bytes()
    site.cached_site(c, -80.0, -137.4, "IAU_2015:30135", cache)  # another site, another entry
    assert len(made) == 2
    assert read_raster(c.site_base).data[0, 0] == np.float32(-80.0 - 137.4 + 1)
    for run in (a, b, c):  # only whole files in the run folders, no temporary of its own
        assert not list(run.root.rglob("*.part*"))
    assert [p.name for p in cache.glob("*.part*")] == ["site_unfinished.part1"]
