"""The sun from an epoch (nodes/lander_camera/ephemeris.py) against the Moon's phases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nodes.lander_camera.camera import PinholeCamera, look_at
from nodes.lander_camera.ephemeris import sun_direction_body_fixed, utc_to_tdb_s
from nodes.lander_camera.frames import body_fixed_to_latlon
from nodes.lander_camera.hil import HilServer, RequestError
from nodes.lander_camera.render import Renderer
from nodes.lander_camera.scene import load_scene, relight
from nodes.lander_camera.testset import make_tileset


def subsolar(t):
    lat, lon, _ = body_fixed_to_latlon(sun_direction_body_fixed(t) * 1737400.0)
    return float(lat), float(lon)


@pytest.mark.parametrize(
    "when, lon",
    [
        ((2024, 1, 25, 17, 54), 0.0),  # full moon: the sun behind the Earth, over the near side
        ((2024, 2, 9, 22, 59), 180.0),  # new moon: over the far side
        ((2024, 2, 16, 15, 1), 90.0),  # first quarter: over the east limb
        ((2024, 3, 3, 15, 23), -90.0),  # last quarter: over the west limb
    ],
)
def test_subsolar_point_follows_the_phases(when, lon):
    """Published phase times (UTC); the sub-solar longitude within the libration (8 deg),
    its latitude within the lunar equator's tilt to the ecliptic (1.54 deg)."""
    la, lo = subsolar(utc_to_tdb_s(*when))
    assert abs((lo - lon + 180.0) % 360.0 - 180.0) < 10.0, lo
    assert abs(la) < 1.6, la


def test_subsolar_point_moves_one_synodic_turn_a_month():
    t = utc_to_tdb_s(2024, 3, 10)
    steps = [subsolar(t + k * 86400.0)[1] for k in range(3)]
    rate = [((b - a + 180.0) % 360.0) - 180.0 for a, b in zip(steps[:-1], steps[1:], strict=True)]
    assert all(abs(r + 360.0 / 29.53) < 0.6 for r in rate), rate


def test_a_request_at_an_epoch_renders_under_that_sun(tmp_path):
    idx = make_tileset(
        tmp_path,
        base="synthetic",
        site_size_m=30.0,
        base10_size_m=600.0,
        synthetic_size_m=6000.0,
        seed=5,
    )
    scene = load_scene(idx, 135.0, 12.0)
    srv = HilServer(Renderer(scene, PinholeCamera.from_fov(40, 32, 50.0)))
    t = utc_to_tdb_s(2024, 1, 25, 17, 54)
    g = np.array([scene.site["x"], scene.site["y"], 0.0])
    g[2] = float(scene.height(g[0], g[1]))
    C = g + [20.0, -30.0, 80.0]
    R = look_at(C, g)
    rep, f, _ = srv.handle({"t": 1.0, "R": R.tolist(), "C": C.tolist(), "sun": {"epoch_tdb_s": t}})
    d = scene.site_frame.axes.T @ sun_direction_body_fixed(t)
    el = math.degrees(math.asin(d[2]))
    assert abs(rep["sun"]["el_deg"] - el) < 1e-5 and np.allclose(
        rep["sun"]["dir"], d, atol=1e-6
    )  # kept to 1e-6 deg
    # the site at 8 N 38 W with the sun over about 0 N 3 E: some 40-50 deg high
    assert 35.0 < el < 60.0, el
    want = Renderer(relight(scene, rep["sun"]["az_deg"], el), srv.base.camera).render(R, C, 1.0)
    assert np.array_equal(f.image, want.image)
    with pytest.raises(RequestError, match="below the horizon"):  # new moon: night there
        srv.handle(
            {
                "t": 1.0,
                "R": R.tolist(),
                "C": C.tolist(),
                "sun": {"epoch_tdb_s": utc_to_tdb_s(2024, 2, 9, 22, 59)},
            }
        )
    with pytest.raises(RequestError, match="exactly one of"):
        srv.handle(
            {"t": 1.0, "R": R.tolist(), "C": C.tolist(), "sun": {"epoch_tdb_s": t, "az_deg": 3.0}}
        )
