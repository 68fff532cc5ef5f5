"""A descent trajectory from high altitude to touchdown on the landing site.

Altitude falls geometrically (a constant relative descent rate, h(t) = h0 exp(-t / tau)),
the horizontal distance to go as (h / h0)^1.5, so the flight path steepens from about
atan(h0 / offset) to vertical; the camera looks at the site (oblique at first, nadir at
the end) with the top of the image toward the direction of flight.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .camera import look_at


@dataclass
class Pose:
    t: float  # s from the start of the descent
    R: np.ndarray  # 3x3 scene -> camera
    C: np.ndarray  # (3,) scene frame, m
    altitude_m: float  # above the site's ground height


def descent(
    site_xyz,
    n_frames: int = 60,
    h0: float = 20000.0,
    h_end: float = 2.0,
    offset_m: float = 8000.0,
    approach_az_deg: float = 200.0,
    duration_s: float = 600.0,
) -> list[Pose]:
    """Poses from ``h0`` metres above the site down to ``h_end`` (the camera on its legs).

    site_xyz: (3,) the site in the scene frame, z its ground height; approach_az_deg: the
    azimuth (clockwise from north) of the start point as seen from the site; offset_m: the
    horizontal distance at the start.
    """
    site = np.asarray(site_xyz, dtype=np.float64).reshape(3)
    if n_frames < 2 or not (h0 > h_end > 0) or offset_m < 0 or duration_s <= 0:
        raise ValueError(
            f"descent needs n_frames >= 2, h0 > h_end > 0, offset >= 0, duration > 0 "
            f"(got {n_frames}, {h0}, {h_end}, {offset_m}, {duration_s})"
        )
    az = math.radians(approach_az_deg)
    back = np.array([math.sin(az), math.cos(az), 0.0])  # from the site to the start
    tau = duration_s / math.log(h0 / h_end)
    out = []
    for k in range(n_frames):
        t = duration_s * k / (n_frames - 1)
        h = h0 * math.exp(-t / tau)
        d = offset_m * (h / h0) ** 1.5
        C = site + d * back + np.array([0.0, 0.0, h])
        R = look_at(C, site, up=-back)
        out.append(Pose(t, R, C, h))
    return out
