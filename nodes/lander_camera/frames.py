"""The lander camera's two pose frames: the site's tangent frame and the Moon's body-fixed frame.

``site_enu`` (the renderer's scene frame, ``scene``): x, y the easting and northing of the
tiles' projected CRS, z up, metres; the plane z = 0 touches the reference sphere (radius
``radius_m`` of the tile index, the IAU 2015 mean radius 1737.4 km) under the landing site
(``site.x``, ``site.y``), and the terrain is curved away from it (z = h - r^2 / 2R). It is a
Cartesian frame, tangent to the sphere at the site's point S, so the two frames differ by
one rigid motion:

    X_body = S + A (p - (site.x, site.y, 0)),     A = [e | n | u]

with u the radial (up) unit vector at S and e, n the CRS's grid east and north at S, made
orthonormal in the tangent plane (e: the grid east direction, n = u x e; in a conformal
CRS, e.g. the polar stereographic IAU_2015:30135, grid north is exactly n; the grid's
rotation against true north at the site, 137 deg at the paper's polar site, is in A).

``moon_body_fixed``: Cartesian coordinates of the IAU_2015 Moon body-fixed frame (the frame
of the IAU rotation model, in which IAU_2015:30100 latitudes and longitudes are given),
metres from the Moon's centre: X toward latitude 0 longitude 0, Z toward the north pole,
Y = Z x X; a point at planetocentric latitude phi, longitude lambda and height h above the
sphere is (R + h) (cos phi cos lambda, cos phi sin lambda, sin phi).

The site's latitude and longitude come from the tiles' CRS (the inverse projection of
``site.x``, ``site.y``); only for a tile set without a lunar CRS ("bin", "") they are the
index's ``site.lat``/``site.lon``, with grid north taken as true north.

Poses: ``R`` rotates frame vectors into the camera, ``C`` is the camera centre; in the
body-fixed frame R_body = R A^T and C_body = S + A (C - s0). The scene approximates the
Moon near the site (see ``scene``): a DEM point at distance r from the site is displaced
by about h r / R (< 25 m at 20 km for 2 km of relief) from where its latitude, longitude
and height put it; poses convert exactly (a pose given in either frame renders the same
image).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MOON_RADIUS_M = 1737400.0  # IAU 2015 mean radius of the Moon
SITE_ENU = "site_enu"
MOON_BODY_FIXED = "moon_body_fixed"
FRAMES = (SITE_ENU, MOON_BODY_FIXED)


class FrameError(ValueError):
    """An unknown frame name, or a site the frames cannot be placed for."""


def check_frame(name: str) -> str:
    if name not in FRAMES:
        raise FrameError(f"frame must be one of {', '.join(FRAMES)}, got {name!r}")
    return name


def latlon_to_body_fixed(lat_deg, lon_deg, h_m=0.0, radius_m: float = MOON_RADIUS_M) -> np.ndarray:
    """(..., 3) body-fixed X, Y, Z (m) of planetocentric latitude, longitude (deg), height (m)."""
    lat, lon, h = np.broadcast_arrays(
        np.radians(np.asarray(lat_deg, float)),
        np.radians(np.asarray(lon_deg, float)),
        np.asarray(h_m, float),
    )
    r = radius_m + h
    return np.stack(
        [r * np.cos(lat) * np.cos(lon), r * np.cos(lat) * np.sin(lon), r * np.sin(lat)], axis=-1
    )


def body_fixed_to_latlon(X, radius_m: float = MOON_RADIUS_M):
    """(lat_deg, lon_deg, h_m) of body-fixed points (..., 3)."""
    X = np.asarray(X, float)
    rho = np.hypot(X[..., 0], X[..., 1])
    return (
        np.degrees(np.arctan2(X[..., 2], rho)),
        np.degrees(np.arctan2(X[..., 1], X[..., 0])),
        np.hypot(rho, X[..., 2]) - radius_m,
    )


def _has_lunar_crs(crs: str) -> bool:
    return bool(crs) and crs.strip().lower() != "bin"


def crs_to_latlon(crs: str, x, y):
    """Planetocentric (lat, lon) degrees of projected CRS points, through PROJ."""
    from rasterio.crs import CRS
    from rasterio.warp import transform

    from nodes.fusion.blend import geographic_crs

    x, y = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
    try:
        lon, lat = transform(
            CRS.from_string(crs), geographic_crs(crs), x.ravel().tolist(), y.ravel().tolist()
        )
    except Exception as e:  # rasterio raises its own CPLE_* errors
        raise FrameError(f"cannot unproject from the tiles' CRS {crs[:60]!r}: {e}") from None
    lat, lon = np.asarray(lat).reshape(x.shape), np.asarray(lon).reshape(x.shape)
    if not (np.all(np.isfinite(lat)) and np.all(np.isfinite(lon))):
        raise FrameError(f"the site is outside the domain of the CRS {crs[:60]!r}")
    return lat, lon


@dataclass(frozen=True)
class SiteFrame:
    """The rigid motion between ``site_enu`` (the scene) and ``moon_body_fixed``."""

    origin: np.ndarray  # (3,) body-fixed S, the scene point (site x, site y, 0)
    axes: np.ndarray  # (3, 3) A: columns the scene's x, y, z axes in body-fixed
    site_xy: tuple  # (x, y) of the tangent point in the CRS
    lat_deg: float  # of S, planetocentric
    lon_deg: float
    radius_m: float

    @property
    def s0(self) -> np.ndarray:
        return np.array([self.site_xy[0], self.site_xy[1], 0.0])

    def to_body_fixed(self, p) -> np.ndarray:
        """Scene points (..., 3) -> body-fixed (..., 3)."""
        return self.origin + (np.asarray(p, float) - self.s0) @ self.axes.T

    def from_body_fixed(self, X) -> np.ndarray:
        """Body-fixed points (..., 3) -> scene (..., 3)."""
        return self.s0 + (np.asarray(X, float) - self.origin) @ self.axes

    def pose_to(self, frame: str, R, C) -> tuple[np.ndarray, np.ndarray]:
        """A scene pose (R scene -> camera, C) in ``frame``."""
        R, C = np.asarray(R, float), np.asarray(C, float).reshape(3)
        if check_frame(frame) == SITE_ENU:
            return R, C
        return R @ self.axes.T, self.to_body_fixed(C)

    def pose_from(self, frame: str, R, C) -> tuple[np.ndarray, np.ndarray]:
        """A pose given in ``frame`` as a scene pose."""
        R, C = np.asarray(R, float), np.asarray(C, float).reshape(3)
        if check_frame(frame) == SITE_ENU:
            return R, C
        return R @ self.axes, self.from_body_fixed(C)

    def describe(self) -> dict:
        """The transform as JSON-able numbers (for poses.json)."""
        return {
            "to": MOON_BODY_FIXED,
            "formula": "X_body = origin + axes @ (p - [site_x, site_y, 0])",
            "origin_m": self.origin.tolist(),
            "axes": self.axes.tolist(),
            "site_xy": list(self.site_xy),
            "lat_deg": self.lat_deg,
            "lon_deg": self.lon_deg,
            "radius_m": self.radius_m,
        }


def site_frame(site: dict, crs: str, radius_m: float = MOON_RADIUS_M) -> SiteFrame:
    """The ``SiteFrame`` of a tile index's ``site`` (x, y; lat, lon) and ``crs``."""
    xs, ys = float(site["x"]), float(site["y"])
    if _has_lunar_crs(crs):
        d = 10.0  # metres: central differences of the projection
        lat, lon = crs_to_latlon(crs, [xs, xs + d, xs - d, xs, xs], [ys, ys, ys, ys + d, ys - d])
        P = latlon_to_body_fixed(lat, lon, 0.0, radius_m)
        S = P[0]
        u = S / np.linalg.norm(S)
        e = P[1] - P[2]
        if np.linalg.norm(P[3] - P[4]) < 1e-6 or np.linalg.norm(e) < 1e-6:
            raise FrameError(f"the CRS {crs[:60]!r} is singular at the site")
        lat0, lon0 = float(lat[0]), float(lon[0])
    else:
        if "lat" not in site or "lon" not in site:
            raise FrameError("the tile set has no lunar CRS and its site no lat/lon")
        lat0, lon0 = float(site["lat"]), float(site["lon"])
        if abs(abs(lat0) - 90.0) < 1e-9:
            raise FrameError("a site at a pole needs a CRS to tell its grid axes")
        S = latlon_to_body_fixed(lat0, lon0, 0.0, radius_m)
        u = S / np.linalg.norm(S)
        la = math.radians(lon0)
        e = np.array([-math.sin(la), math.cos(la), 0.0])  # true east (north = u x e)
    e = e - (e @ u) * u
    e /= np.linalg.norm(e)
    n = np.cross(u, e)
    return SiteFrame(
        np.asarray(S, float), np.stack([e, n, u], axis=1), (xs, ys), lat0, lon0, float(radius_m)
    )
