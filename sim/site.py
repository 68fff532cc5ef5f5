"""``python -m sim.site``: the simulated lunar site as files, the stand-in for the orbital DEMs
an operator would give: ``site/base.tif`` (``sim.lunar.make_base_dem``, 10 m, Kaguya-like)
over ``site/global.tif`` (``make_global_dem``, the coarse layer) in the run folder ``out``;
then it reports ready and stays up until the run ends (the fusion node, started after it,
reads them: ``base_kind = "site"``, launch/pel_scan.toml)."""

from __future__ import annotations

import sys

from nodes.lib.run_folder import RunFolder
from nodes.runtime import Node, Param

PARAMS = {
    "out": Param(str, None, "the run's folder: site/ goes there"),
    "site_lat": Param(float, -89.4427, "the site's latitude (the paper's model 5 site)", "deg"),
    "site_lon": Param(float, -137.3979, "the site's longitude", "deg"),
    "base_crs": Param(str, "IAU_2015:30135", "the projected CRS of both rasters"),
}


def write_site(run: RunFolder, lat: float, lon: float, crs: str) -> None:
    """The site's global and base DEMs (GeoTIFF, each written beside and renamed)."""
    from nodes.lib.geotiff import write_raster
    from sim.lunar import make_base_dem, make_global_dem

    coarse = make_global_dem(lat, lon, crs=crs)
    write_raster(run.site_global, coarse)
    write_raster(run.site_base, make_base_dem(lat, lon, crs=crs, coarse=coarse))


def main(argv=None) -> int:
    node = Node("site", PARAMS, argv)
    p = node.params
    run = RunFolder(p["out"])
    run.site.mkdir(parents=True, exist_ok=True)
    write_site(run, p["site_lat"], p["site_lon"], p["base_crs"])
    node.log.info("lunar site at %.4f, %.4f written to %s", p["site_lat"], p["site_lon"], run.site)
    node.ready()
    for _ in node.events():
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
