"""The fusion node's base DEM from the run folder's ``site/`` (what ``sim.site`` writes): the
rasters it reads are the ones written, and a run folder without them is named."""

import numpy as np
import pytest

from nodes.fusion.__main__ import load_base
from nodes.lib.geotiff import Raster, RasterError, write_raster
from nodes.lib.run_folder import RunFolder

CRS = "IAU_2015:30135"


def params(out) -> dict:
    return {
        "out": str(out),
        "base": "",
        "base_kind": "site",
        "base_scale": 1.0,
        "global_dem": "",
        "site_lat": -89.4427,
        "site_lon": -137.3979,
        "base_crs": CRS,
    }


def test_the_base_and_the_coarse_layer_come_from_the_run_folders_site(tmp_path):
    rng = np.random.default_rng(3)
    run = RunFolder(tmp_path)
    base = Raster(rng.normal(size=(40, 50)).astype(np.float32), -1000.0, 800.0, 10.0, CRS)
    coarse = Raster(rng.normal(size=(20, 20)).astype(np.float32), -5000.0, 5000.0, 100.0, CRS)
    write_raster(run.site_base, base)
    write_raster(run.site_global, coarse)
    got_base, got_coarse = load_base(params(tmp_path))
    for got, want in ((got_base, base), (got_coarse, coarse)):
        assert np.array_equal(got.data, want.data)
        assert (got.x0, got.y_top, got.res) == (want.x0, want.y_top, want.res)


def test_a_run_folder_without_a_site_is_named(tmp_path):
    with pytest.raises((RasterError, OSError), match="base.tif"):
        load_base(params(tmp_path))
