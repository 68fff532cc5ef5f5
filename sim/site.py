"""``python -m sim.site``: the simulated lunar site as files, the stand-in for the orbital DEMs
an operator would give: ``site/base.tif`` (``sim.lunar.make_base_dem``, 10 m, Kaguya-like)
over ``site/global.tif`` (``make_global_dem``, the coarse layer) in the run folder ``out``;
then it reports ready and stays up until the run ends (the fusion node, started after it,
reads them: ``base_kind = "site"``, launch/pel_scan.toml). With ``cache_dir`` (or
``$REGOLAB_SIM_CACHE``, as the testbed's terrain) a site made once is copied, not made again:
the same files, the same bytes."""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
from pathlib import Path

from nodes.lib.run_folder import RunFolder
from nodes.runtime import Node, Param
from nodes.runtime.atomic import folder_made_once, replaced_when_complete

PARAMS = {
    "out": Param(str, None, "the run's folder: site/ goes there"),
    "site_lat": Param(float, -89.4427, "the site's latitude (the paper's model 5 site)", "deg"),
    "site_lon": Param(float, -137.3979, "the site's longitude", "deg"),
    "base_crs": Param(str, "IAU_2015:30135", "the projected CRS of both rasters"),
    "cache_dir": Param(str, "", "site cache folder; empty: $REGOLAB_SIM_CACHE or none"),
}
SITE_VERSION = 2  # bump when sim.lunar's site generators change (invalidates caches)


def write_site(run: RunFolder, lat: float, lon: float, crs: str) -> None:
    """The site's global and base DEMs (GeoTIFF, each written beside and renamed)."""
    from nodes.lib.geotiff import write_raster
    from sim.lunar import make_base_dem, make_global_dem

    coarse = make_global_dem(lat, lon, crs=crs)
    write_raster(run.site_global, coarse)
    write_raster(run.site_base, make_base_dem(lat, lon, crs=crs, coarse=coarse))


def cached_site(run: RunFolder, lat: float, lon: float, crs: str, cache: Path) -> None:
    """``write_site`` through ``cache``: the site of these arguments made there once
    (``folder_made_once``), then copied into the run folder, each file under a temporary
    name first."""
    key = hashlib.sha1(repr((SITE_VERSION, lat, lon, crs)).encode()).hexdigest()[:12]
    made = RunFolder(
        folder_made_once(cache / f"site_{key}", lambda d: write_site(RunFolder(d), lat, lon, crs))
    )
    for src, dst in ((made.site_global, run.site_global), (made.site_base, run.site_base)):
        with replaced_when_complete(dst) as part:
            shutil.copyfile(src, part)


def main(argv=None) -> int:
    node = Node("site", PARAMS, argv)
    p = node.params
    run = RunFolder(p["out"])
    run.site.mkdir(parents=True, exist_ok=True)
    cache = p["cache_dir"] or os.environ.get("REGOLAB_SIM_CACHE")
    if cache:
        cached_site(run, p["site_lat"], p["site_lon"], p["base_crs"], Path(cache))
    else:
        write_site(run, p["site_lat"], p["site_lon"], p["base_crs"])
    node.log.info("lunar site at %.4f, %.4f written to %s", p["site_lat"], p["site_lon"], run.site)
    node.ready()
    for _ in node.events():
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
