"""Occlusions at a step: model 4's ridge (a ~19 cm cliff at the small scale) seen by pairs
that straddle it. SGM draws a disparity ramp across the pixels of the left image that the
right camera cannot see (the foot of the cliff); the ramp is 1-6 px off, which a 3 px
left-right check lets through (1 px of disparity is 12-25 mm of height here). The stereo
node's check allows only 0.5 px where the disparity spans more than 1.5 px within 4 columns
(``lr_edge_radius``): it must remove most of the ramp, measured as height errors of the
back-projected pixels against the simulation's terrain, and leave smooth terrain alone."""

from dataclasses import replace

import numpy as np
import pytest

from nodes.fusion.dem import backproject
from nodes.lib.debayer import bayer_to_gray_half
from nodes.runtime.params import defaults
from nodes.stereo.__main__ import PARAMS, match_params
from nodes.stereo.matcher import match_pair


@pytest.fixture(scope="module")
def ridge():
    from sim.scenario import Scenario

    sc = Scenario(model=4, seed=1, scale="small")
    cam = sc.rig.cameras[0]
    img = {st: bayer_to_gray_half(sc.render(cam.name, st)["bayer"]) for st in (1, 2, 3)}
    return sc, cam, img


def height_errors(sc, cam, img, a, b, params):
    z = (sc.plan.nominal_height - sc.plan.relief, sc.plan.nominal_height + sc.plan.relief)
    half = cam.half()
    res = match_pair(
        img[a],
        img[b],
        half.K,
        half.dist,
        *sc.true_pose(a, cam.name),
        *sc.true_pose(b, cam.name),
        z,
        params,
    )
    A = res.arrays
    P = backproject(np.where(A["valid"], A["depth"], np.nan), A["K"], A["R"], A["C"])
    ok = np.isfinite(P[..., 2])
    return ok.mean(), P[..., 2][ok] - sc.terrain.height_at(P[..., 0][ok], P[..., 1][ok])


@pytest.mark.parametrize("a,b,min_valid", [(1, 2, 0.65), (1, 3, 0.45)])
def test_node_lr_check_removes_the_occlusion_ramp(ridge, a, b, min_valid):
    sc, cam, img = ridge
    node = match_params(defaults(PARAMS))
    assert node.lr_max_diff == 3 and node.lr_edge_radius == 4
    v_old, e_old = height_errors(sc, cam, img, a, b, replace(node, lr_edge_radius=0))
    v_new, e_new = height_errors(sc, cam, img, a, b, node)
    rms = lambda e: float(np.sqrt(np.mean(e * e)))  # noqa: E731
    gross = lambda e: float(np.mean(np.abs(e) > 0.02))  # noqa: E731
    msg = (
        f"cam0/{a}-{b}: valid {v_old:.3f} -> {v_new:.3f}, > 20 mm {100 * gross(e_old):.2f} -> "
        f"{100 * gross(e_new):.2f} %, rms {1e3 * rms(e_old):.1f} -> {1e3 * rms(e_new):.1f} mm"
    )
    print(msg)
    # measured: > 20 mm 2.06 -> 1.43 % (1-2), 2.61 -> 0.82 % (1-3); rms 15 -> 10.6, 26 -> 9.6 mm
    # (1.75 -> 1.10 % on 1-2 before the sub-pixel fit on the images: on this short baseline,
    # 1 px is ~50 mm, and the 3 x 3 window's noise takes a few pixels past 20 mm)
    assert gross(e_new) < 0.7 * gross(e_old) and gross(e_new) < 0.016, msg
    assert rms(e_new) < 0.8 * rms(e_old) and rms(e_new) < 0.013, msg
    # the check must not throw the terrain away with the ramps
    assert v_new > min_valid and v_new > v_old - 0.1, msg


def test_edge_check_leaves_smooth_terrain_alone():
    """Model 3's bowls (slopes, no steps): the edge tolerance must not cost valid pixels."""
    from sim.scenario import Scenario

    sc = Scenario(model=3, seed=1, scale="small")
    cam = sc.rig.cameras[0]
    img = {st: bayer_to_gray_half(sc.render(cam.name, st)["bayer"]) for st in (1, 2)}
    node = match_params(defaults(PARAMS))
    v_old, e_old = height_errors(sc, cam, img, 1, 2, replace(node, lr_edge_radius=0))
    v_new, e_new = height_errors(sc, cam, img, 1, 2, node)
    msg = (
        f"valid {v_old:.4f} -> {v_new:.4f}, |e| median {1e3 * np.median(np.abs(e_old)):.2f} -> "
        f"{1e3 * np.median(np.abs(e_new)):.2f} mm"
    )
    print(msg)
    # measured (sub-pixel window 5 x 5): valid 0.7378 -> 0.7367, |e| median 2.17 -> 2.17 mm
    assert v_new > v_old - 0.01, msg
    assert np.median(np.abs(e_new)) <= 1.02 * np.median(np.abs(e_old)), msg
