"""The sun's direction in the Moon's body-fixed frame at an epoch.

Time base: TDB seconds past J2000 (2000-01-01 12:00:00 TDB), SPICE's "ephemeris time".

The Sun's and the Moon's positions come from ERFA (``pyerfa``): ``epv00`` (the Earth's
heliocentric position, ICRS axes) and ``moon98`` (the Moon's geocentric position, GCRS,
whose axes are the ICRS's); the Sun seen from the Moon's centre is -Earth_helio - Moon_geo.
The Moon's orientation is the IAU WGCCRE 2015 rotation model (Archinal et al. 2018, as in
2009: pole right ascension alpha0, declination delta0 and prime meridian W with the
thirteen E1..E13 terms), the model of the IAU_2015 body-fixed frame ``frames.py`` uses:
ICRF -> body-fixed = Rz(W) Rx(90 deg - delta0) Rz(90 deg + alpha0).

The parallax of the site on the Moon (1737 km against 1 au) turns the direction by less
than 0.001 deg and is left out: one direction for the whole scene.
"""

from __future__ import annotations

import math

import numpy as np

J2000_JD = 2451545.0
DAY_S = 86400.0


def moon_orientation(d: float) -> tuple[float, float, float]:
    """(alpha0, delta0, W) in degrees of the IAU 2015 Moon model, d days of TDB past J2000."""
    T = d / 36525.0
    E = [
        math.radians(v)
        for v in (
            125.045 - 0.0529921 * d,
            250.089 - 0.1059842 * d,
            260.008 + 13.0120009 * d,
            176.625 + 13.3407154 * d,
            357.529 + 0.9856003 * d,
            311.589 + 26.4057084 * d,
            134.963 + 13.0649930 * d,
            276.617 + 0.3287146 * d,
            34.226 + 1.7484877 * d,
            15.134 - 0.1589763 * d,
            119.743 + 0.0036096 * d,
            239.961 + 0.1643573 * d,
            25.053 + 12.9590088 * d,
        )
    ]
    s = [math.sin(e) for e in E]
    c = [math.cos(e) for e in E]
    alpha = (
        269.9949
        + 0.0031 * T
        - 3.8787 * s[0]
        - 0.1204 * s[1]
        + 0.0700 * s[2]
        - 0.0172 * s[3]
        + 0.0072 * s[5]
        - 0.0052 * s[9]
        + 0.0043 * s[12]
    )
    delta = (
        66.5392
        + 0.0130 * T
        + 1.5419 * c[0]
        + 0.0239 * c[1]
        - 0.0278 * c[2]
        + 0.0068 * c[3]
        - 0.0029 * c[5]
        + 0.0009 * c[6]
        + 0.0008 * c[9]
        - 0.0009 * c[12]
    )
    W = (
        38.3213
        + 13.17635815 * d
        - 1.4e-12 * d * d
        + 3.5610 * s[0]
        + 0.1208 * s[1]
        - 0.0642 * s[2]
        + 0.0158 * s[3]
        + 0.0252 * s[4]
        - 0.0066 * s[5]
        - 0.0047 * s[6]
        - 0.0046 * s[7]
        + 0.0028 * s[8]
        + 0.0052 * s[9]
        + 0.0040 * s[10]
        + 0.0019 * s[11]
        - 0.0044 * s[12]
    )
    return alpha, delta, W % 360.0


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])


def icrf_to_moon_body_fixed(d: float) -> np.ndarray:
    """3x3 rotation taking ICRF vectors into the IAU 2015 Moon body-fixed frame."""
    a, dl, w = (math.radians(v) for v in moon_orientation(d))
    return _rz(w) @ _rx(math.pi / 2 - dl) @ _rz(math.pi / 2 + a)


def sun_direction_body_fixed(epoch_tdb_s: float) -> np.ndarray:
    """Unit vector from the Moon's centre toward the Sun, Moon body-fixed, at the epoch."""
    import erfa

    if not math.isfinite(epoch_tdb_s) or abs(epoch_tdb_s) > 200 * 365.25 * DAY_S:
        raise ValueError(f"epoch_tdb_s must be within 200 years of J2000, got {epoch_tdb_s}")
    d = epoch_tdb_s / DAY_S
    pvh, _ = erfa.epv00(J2000_JD, d)
    moon = erfa.moon98(J2000_JD, d)
    v = -np.asarray(pvh[0], float) - np.asarray(moon[0], float)  # au, ICRS axes
    v = icrf_to_moon_body_fixed(d) @ v
    return v / np.linalg.norm(v)


def utc_to_tdb_s(
    year: int, month: int, day: int, hour: int = 0, minute: int = 0, second: float = 0.0
) -> float:
    """TDB seconds past J2000 of a UTC date (leap seconds from ERFA; TDB - TT, < 2 ms, left out)."""
    import erfa

    u1, u2 = erfa.dtf2d("UTC", year, month, day, hour, minute, second)
    a1, a2 = erfa.utctai(u1, u2)
    t1, t2 = erfa.taitt(a1, a2)
    return ((t1 - J2000_JD) + t2) * DAY_S
