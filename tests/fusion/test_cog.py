"""Products as Cloud Optimized GeoTIFFs: valid by rio-cogeo, with overviews, the lunar CRS and
the heights kept."""

import numpy as np
import rasterio
from rio_cogeo.cogeo import cog_validate

from nodes.lib.geotiff import Raster, read_raster, write_raster


def test_a_lunar_tile_as_a_cog_is_valid_and_keeps_crs_and_heights(tmp_path):
    rng = np.random.default_rng(3)
    h = np.cumsum(rng.normal(0, 0.3, (1100, 1300)), axis=1).astype(np.float32)
    h[:40, :50] = np.nan
    r = Raster(h, 2000.0, -4000.0, 10.0, "IAU_2015:30135", {"layer": "base"})
    cog = write_raster(tmp_path / "tile.tif", r, cog=True)
    plain = write_raster(tmp_path / "plain.tif", r)
    valid, errors, warnings = cog_validate(str(cog))
    assert valid and not errors and not warnings, (errors, warnings)
    assert not cog_validate(str(plain))[0]  # the check can fail: a plain GeoTIFF is no COG
    with rasterio.open(cog) as src:
        assert src.overviews(1) and src.block_shapes[0] == (512, 512)
        assert "South Polar" in src.crs.to_wkt()
    back = read_raster(cog)
    assert back.crs == "IAU_2015:30135" and back.tags["layer"] == "base"
    assert (back.x0, back.y_top, back.res) == (2000.0, -4000.0, 10.0)
    assert np.array_equal(np.isnan(back.data), np.isnan(h))
    assert np.array_equal(back.data[~np.isnan(h)], h[~np.isnan(h)])
