"""Truth layers (nodes/lander_camera/truth.py) against terrain whose answer is known."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nodes.lander_camera.camera import PinholeCamera, look_at
from nodes.lander_camera.hil import HilServer, unpack_array
from nodes.lander_camera.render import Renderer
from nodes.lander_camera.scene import Layer, build_scene

from .test_render import crater_scene

SLOPE = 20.0


def plane_scene(sun_az: float, sun_el: float):
    """Every layer the plane z = tan(20 deg) x (rising to the east): a 0.3 m site of 60 m in
    a 10 m base of 2 km in a 100 m base of 20 km."""
    a = math.tan(math.radians(SLOPE))
    layers = []
    for name, prio, res, half in (
        ("base", 0, 100.0, 10000.0),
        ("base10", 1, 10.0, 1000.0),
        ("site", 2, 0.3, 30.0),
    ):
        n = int(round(2 * half / res))
        x0 = -half + res / 2
        xs = x0 + np.arange(n) * res
        h = np.tile((a * xs).astype(np.float32), (n, 1))
        layers.append(Layer(name, prio, res, x0, half - res / 2, h))
    return build_scene(layers, {"x": 0.0, "y": 0.0}, 1737400.0, sun_az, sun_el, True)


def layers_of(server, C, target, names, **extra):
    body = {"t": 1.0, "R": look_at(C, target).tolist(), "C": list(C), "layers": names, **extra}
    rep, f, _ = server.handle(body)
    return {k: unpack_array(v) for k, v in rep["layers"].items()}, f


@pytest.fixture(scope="module")
def plane():
    s = plane_scene(90.0, 30.0)  # the sun in the east, 30 deg high
    # the finest level everywhere: the band-limited levels leave the plane near tile borders
    return HilServer(Renderer(s, PinholeCamera.from_fov(48, 40, 60.0), noise=False, lod_bias=0.0))


def test_plane_normal_slope_incidence_hazard(plane):
    C = np.array([-20.0, -70.0, 60.0])
    L, f = layers_of(
        plane,
        C,
        (0.0, 0.0, 0.0),
        ["position", "normal", "slope_deg", "incidence_deg", "shadow", "hazard", "site", "tile"],
    )
    ok = np.isfinite(f.range)
    assert ok.mean() > 0.95
    a = math.tan(math.radians(SLOPE))
    P = L["position"][ok].astype(np.float64)
    drop = (P[:, 0] ** 2 + P[:, 1] ** 2) / (2 * 1737400.0)
    assert np.abs(P[:, 2] - (a * P[:, 0] - drop)).max() < 5e-3  # the hits are on the plane
    n_true = np.array([-a, 0.0, 1.0]) / math.hypot(a, 1.0)
    assert np.abs(L["normal"][ok] - n_true).max() < 1e-3
    assert np.abs(L["slope_deg"][ok] - SLOPE).max() < 0.05
    # the normal leans west, the sun is east: incidence = 90 - (30 - 20) deg
    assert np.abs(L["incidence_deg"][ok] - 80.0).max() < 0.05
    assert (L["shadow"][ok] == 0).all() and (L["hazard"][ok] == 1).all()
    assert (L["shadow"][~ok] == 255).all()
    # the site mask is where the hits fall on the 0.3 m tile
    inside = (np.abs(P[:, 0]) < 29.85) & (np.abs(P[:, 1]) < 29.85)
    border = (np.abs(np.abs(P[:, 0]) - 29.85) < 0.5) | (np.abs(np.abs(P[:, 1]) - 29.85) < 0.5)
    assert np.array_equal(L["site"][ok][~border] == 1, inside[~border])
    assert 0.1 < inside.mean() < 0.9
    assert set(np.unique(L["tile"][ok])) <= {0, 1, 2}
    hz, _ = layers_of(plane, C, (0.0, 0.0, 0.0), ["hazard"], hazard_slope_deg=25.0)
    assert (hz["hazard"][ok] == 0).all()


def test_sun_behind_the_slope_is_shadow(plane):
    """The same plane under a sun 15 deg high in the east: it faces away, all in shadow."""
    C = np.array([-20.0, -70.0, 60.0])
    L, f = layers_of(
        plane, C, (0.0, 0.0, 0.0), ["shadow", "incidence_deg"], sun={"az_deg": 90.0, "el_deg": 15.0}
    )
    ok = np.isfinite(f.range)
    assert (L["shadow"][ok] == 1).all()
    assert np.abs(L["incidence_deg"][ok] - 95.0).max() < 0.05


def test_shadow_mask_is_where_the_image_is_dark():
    """Craters under a low sun: the shadow mask marks the pixels lit only by the ambient
    term, and no sunlit pixel."""
    s = crater_scene(sun_el=4.0)
    r = Renderer(s, PinholeCamera.from_fov(160, 120, 40.0), noise=False, lod_bias=0.0)
    srv = HilServer(r)
    C = np.array([-30.0, -60.0, 80.0])
    L, f = layers_of(srv, C, (0.0, 0.0, 0.0), ["shadow"])
    ok = np.isfinite(f.range)
    sh = L["shadow"] == 1
    assert 0.02 < sh[ok].mean() < 0.9
    dark = f.radiance < r.albedo * r.ambient * 1.5
    # away from shadow edges (a pixel's footprint straddles them) the two agree
    from scipy.ndimage import binary_erosion

    core_sh = binary_erosion(sh, iterations=2)
    core_lit = binary_erosion(ok & ~sh, iterations=2)
    assert dark[core_sh].mean() > 0.97, dark[core_sh].mean()
    assert (~dark[core_lit]).mean() > 0.97, (~dark[core_lit]).mean()


def test_hazard_marks_the_stones_of_the_feature_list():
    """Stones listed in the bin frame, placed x100 with a 30 deg heading: the hazard layer
    marks the hits inside each big stone's footprint (checked back in the bin frame with
    the generator's own ellipse), not the small stone, and nothing else on a flat site."""
    from nodes.lander_camera.truth import stones_in_crs

    layers = []
    for name, prio, res, half in (("base", 0, 100.0, 10000.0), ("site", 2, 0.3, 30.0)):
        n = int(round(2 * half / res))
        layers.append(
            Layer(name, prio, res, -half + res / 2, half - res / 2, np.zeros((n, n), np.float32))
        )
    site = {"x": 500.0, "y": -200.0, "bin_centre": [3.0, 2.5], "scale": 100.0, "heading_deg": 30.0}
    for L in layers:
        L.x0 += site["x"]
        L.y0 += site["y"]
    s = build_scene(layers, site, 1737400.0, 135.0, 30.0, True)
    feats = {
        "frame": "bin",
        "features": [
            {
                "kind": "stone",
                "centre": [3.05, 2.52],
                "semi_axes": [0.04, 0.02],
                "angle_deg": 20.0,
                "sharp": False,
            },
            {
                "kind": "stone",
                "centre": [2.9, 2.45],
                "semi_axes": [0.03, 0.025],
                "angle_deg": 70.0,
                "sharp": True,
            },
            {
                "kind": "stone",
                "centre": [3.0, 2.6],
                "semi_axes": [0.001, 0.001],
                "angle_deg": 0.0,
                "sharp": False,
            },
            {"kind": "crater", "centre": [3.0, 2.5], "diameter": 0.1},
        ],
    }
    stones = stones_in_crs(feats, site)
    assert stones.shape == (3, 6)
    srv = HilServer(
        Renderer(s, PinholeCamera.from_fov(96, 96, 60.0), noise=False, lod_bias=0.0), stones=stones
    )
    C = np.array([500.0, -200.0, 40.0])
    L, f = layers_of(srv, C, (500.0, -200.0, 0.0), ["hazard", "position"])
    P = L["position"].reshape(-1, 3).astype(np.float64)
    hz = L["hazard"].ravel()
    ok = np.isfinite(P[:, 0])
    # back to the bin frame: turn counterclockwise by the heading, / scale, + bin centre
    h = math.radians(30.0)
    dx, dy = (P[:, 0] - 500.0) / 100.0, (P[:, 1] + 200.0) / 100.0
    bx = 3.0 + dx * math.cos(h) - dy * math.sin(h)
    by = 2.5 + dx * math.sin(h) + dy * math.cos(h)
    want = np.zeros(P.shape[0], bool)
    for st in feats["features"][:2]:
        a, b = st["semi_axes"]
        c, sn = math.cos(math.radians(st["angle_deg"])), math.sin(math.radians(st["angle_deg"]))
        u = ((bx - st["centre"][0]) * c + (by - st["centre"][1]) * sn) / a
        v = (-(bx - st["centre"][0]) * sn + (by - st["centre"][1]) * c) / b
        want |= (np.maximum(abs(u), abs(v)) <= 1) if st["sharp"] else (u * u + v * v <= 1)
    assert want[ok].sum() > 40  # both stones are in view
    assert np.array_equal(hz[ok] == 1, want[ok])
    L2, _ = layers_of(srv, C, (500.0, -200.0, 0.0), ["hazard"], hazard_size_m=9.0)
    assert (L2["hazard"].ravel()[ok] == 0).all()  # 9 m: bigger than both (8 m, 6 m)


def test_landing_site_layer_is_the_outline_placed_on_the_moon():
    """A landing site's outline (bin frame, an ellipse) placed x100 with a 30 deg heading:
    the layer marks the hits inside it, checked back in the bin frame against the ellipse."""
    from nodes.lander_camera.truth import landing_sites_in_crs

    n = 200
    layers = [
        Layer("base", 0, 100.0, -9950.0, 9950.0, np.zeros((n, n), np.float32)),
        Layer("site", 2, 0.3, -29.85, 29.85, np.zeros((n, n), np.float32)),
    ]
    site = {"x": 0.0, "y": 0.0, "bin_centre": [3.0, 2.5], "scale": 100.0, "heading_deg": 30.0}
    s = build_scene(layers, site, 1737400.0, 135.0, 30.0, True)
    cx, cy, a, b, ang = 3.06, 2.47, 0.12, 0.07, math.radians(25.0)
    t = np.linspace(0, 2 * np.pi, 181)[:-1]
    outline = np.column_stack(
        [
            cx + a * np.cos(t) * math.cos(ang) - b * np.sin(t) * math.sin(ang),
            cy + a * np.cos(t) * math.sin(ang) + b * np.sin(t) * math.cos(ang),
        ]
    )
    doc = {"frame": "bin", "sites": [{"centre": [cx, cy], "outline": outline.tolist()}]}
    srv = HilServer(
        Renderer(s, PinholeCamera.from_fov(80, 80, 60.0), noise=False, lod_bias=0.0),
        landing_sites=landing_sites_in_crs(doc, site),
    )
    L, f = layers_of(srv, np.array([0.0, 0.0, 45.0]), (0.0, 0.0, 0.0), ["landing_site", "position"])
    P = L["position"].reshape(-1, 3).astype(np.float64)
    ok = np.isfinite(P[:, 0])
    h = math.radians(30.0)
    dx, dy = P[:, 0] / 100.0, P[:, 1] / 100.0
    bx = 3.0 + dx * math.cos(h) - dy * math.sin(h)
    by = 2.5 + dx * math.sin(h) + dy * math.cos(h)
    u = ((bx - cx) * math.cos(ang) + (by - cy) * math.sin(ang)) / a
    v = (-(bx - cx) * math.sin(ang) + (by - cy) * math.cos(ang)) / b
    r2 = u * u + v * v
    got = L["landing_site"].ravel()
    clear = ok & (np.abs(r2 - 1.0) > 0.02)  # off the polygon's chords
    assert 0.05 < (r2[ok] < 1).mean() < 0.9
    assert np.array_equal(got[clear] == 1, r2[clear] < 1.0)
