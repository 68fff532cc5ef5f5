"""GeoTIFF rasters of regolab: float32 heights in metres, nodata set, written atomically.

A raster is north-up: ``transform`` is rasterio's affine (x = x0 + col * res,
y = y_top - row * res) with pixel *corners* at integer coordinates, so the centre of
cell (row, col) is at (x0 + (col + 0.5) res, y_top - (row + 0.5) res).

Two kinds of frame are written:
- lunar rasters carry a lunar CRS (an ``IAU_2015:NNNNN`` code); since GDAL drops the IAU
  authority code on read, the code is also kept in the tag ``REGOLAB_CRS``;
- rasters of the soil bin carry a local engineering CRS, the bin frame (metres, x along the
  long side, y across, z up, origin at the corner where the scan starts), with the tag
  ``REGOLAB_FRAME=bin``.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nodes.runtime.atomic import replaced_when_complete

NODATA = -32768.0
BIN_FRAME_WKT = (
    'LOCAL_CS["regolab bin frame (x along track, y across, z up)",'
    'LOCAL_DATUM["soil bin corner",0],UNIT["metre",1],'
    'AXIS["X",EAST],AXIS["Y",NORTH]]'
)


class RasterError(OSError):
    """A raster could not be read or written; the message names the file."""


@dataclass
class Raster:
    data: np.ndarray  # (rows, cols) float32, NaN where nodata
    x0: float  # left edge, metres in the raster's CRS
    y_top: float  # top edge
    res: float  # cell size, metres (square cells)
    crs: str = "bin"  # "bin" or an authority code such as "IAU_2015:30135"
    tags: dict = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int]:
        return self.data.shape

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the cell edges."""
        r, c = self.data.shape
        return (self.x0, self.y_top - r * self.res, self.x0 + c * self.res, self.y_top)

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """1-D arrays of cell-centre x (cols) and y (rows) coordinates."""
        r, c = self.data.shape
        return (
            self.x0 + (np.arange(c) + 0.5) * self.res,
            self.y_top - (np.arange(r) + 0.5) * self.res,
        )


def _crs_object(code: str):
    from rasterio.crs import CRS

    if code == "bin":
        return CRS.from_wkt(BIN_FRAME_WKT)
    return CRS.from_string(code)


def write_raster(
    path: str | os.PathLike, raster: Raster, nodata: float = NODATA, cog: bool = False
) -> Path:
    """Write ``raster`` as a float32 GeoTIFF; a temporary name is renamed when complete.
    ``cog``: a Cloud Optimized GeoTIFF (GDAL's COG driver: 512-cell blocks, internal
    overviews by averaging, the same CRS and tags), what GIS tools stream and tile."""
    import rasterio
    from rasterio.transform import from_origin

    path = Path(path)
    data = np.asarray(raster.data, dtype=np.float32)
    if data.ndim != 2:
        raise RasterError(f"{path}: a raster must be 2-D, got shape {data.shape}")
    out = np.where(np.isfinite(data), data, np.float32(nodata)).astype(np.float32)
    tags = {str(k): str(v) for k, v in raster.tags.items()}
    tags["REGOLAB_CRS"] = raster.crs
    if raster.crs == "bin":
        tags["REGOLAB_FRAME"] = "bin"
    layout = (
        dict(driver="COG", blocksize=512, overview_resampling="average")
        if cog
        else dict(driver="GTiff", tiled=out.shape[0] >= 256 and out.shape[1] >= 256)
    )
    with replaced_when_complete(path) as tmp:
        try:
            with rasterio.open(
                tmp,
                "w",
                height=out.shape[0],
                width=out.shape[1],
                count=1,
                dtype="float32",
                nodata=nodata,
                crs=_crs_object(raster.crs),
                transform=from_origin(raster.x0, raster.y_top, raster.res, raster.res),
                compress="deflate",
                predictor=3,
                **layout,
            ) as dst:
                dst.write(out, 1)
                dst.update_tags(**tags)
        except Exception as e:
            why = _write_failure(e, path, out.nbytes)  # before the unlink frees the space
            raise RasterError(f"{path}: could not write GeoTIFF ({why})") from e
    return path


def _write_failure(e: BaseException, path: Path, nbytes: int) -> str:
    """The innermost reason of a failed write; GDAL does not pass on ENOSPC, so a full
    device is told from its free space."""
    inner = e
    while (cause := inner.__cause__ or inner.__context__) is not None:
        inner = cause
    why = str(inner) or type(inner).__name__
    try:
        free = shutil.disk_usage(path.parent).free
    except OSError:
        return why
    if free < min(nbytes, 1 << 20):
        why += f"; no space left on device: {free} bytes free in {path.parent}"
    return why


def read_raster(path: str | os.PathLike, scale: float = 1.0) -> Raster:
    """Read band 1 of a GeoTIFF as float32 metres (``value * scale``), NaN for nodata.

    ``scale`` is for products that store heights in other units (the LOLA Kepler file
    in half metres: ``scale=0.5``). Cells more than 0.1 % from square are refused.
    """
    import rasterio

    path = Path(path)
    if not path.is_file():
        raise RasterError(f"raster not found: {path}")
    try:
        with rasterio.open(path) as src:
            a = src.read(1).astype(np.float32)
            nod = src.nodata
            t = src.transform
            tags = src.tags()
            crs = tags.get("REGOLAB_CRS") or (src.crs.to_string() if src.crs else "bin")
    except rasterio.errors.RasterioError as e:
        raise RasterError(f"{path}: not a readable GeoTIFF ({e})") from None
    if abs(abs(t.a) - abs(t.e)) > 1e-3 * abs(t.a) or t.b or t.d:
        raise RasterError(f"{path}: cells must be square and north-up, transform {t}")
    if nod is not None:
        a[a == nod] = np.nan
    a *= np.float32(scale)
    # cells within 0.1 % of square (resampled products such as the Kepler file) count as square
    return Raster(a, t.c, t.f, (abs(t.a) + abs(t.e)) / 2.0, crs, tags)
