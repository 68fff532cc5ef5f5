"""Depth of the simulated testbed against its truth, per pair, in millimetres."""

import numpy as np
import pytest

from nodes.lib.debayer import bayer_to_gray_half
from nodes.stereo.matcher import match_pair


@pytest.fixture(scope="module")
def scenario():
    from sim.scenario import Scenario

    return Scenario(model=3, seed=1, scale="small")


def test_depth_error_per_pair(scenario):
    sc = scenario
    cam = sc.rig.cameras[0]
    half = cam.half()
    img = {st: bayer_to_gray_half(sc.render(cam.name, st)["bayer"]) for st in (1, 2, 3)}
    z = (sc.plan.nominal_height - sc.plan.relief, sc.plan.nominal_height + sc.plan.relief)
    rows = []
    for a, b, min_valid in ((1, 2, 0.7), (1, 3, 0.5)):
        res = match_pair(
            img[a],
            img[b],
            half.K,
            half.dist,
            *sc.true_pose(a, cam.name),
            *sc.true_pose(b, cam.name),
            z,
        )
        A = res.arrays
        w, h = res.rect.size
        truth = sc.true_depth(A["K"], A["dist"], A["R"], A["C"], w, h)
        ok = A["valid"] & np.isfinite(truth)
        e = (A["depth"] - truth)[ok]
        # metres of depth per pixel of disparity at this range and baseline
        px = float(np.median(truth[ok])) ** 2 / (res.rect.focal * res.rect.baseline)
        rows.append(
            (
                f"{cam.name}/{a}-{b}",
                ok.mean(),
                1e3 * np.median(np.abs(e)),
                1e3 * np.median(e),
                1e3 * np.percentile(np.abs(e), 90),
                1e3 * px,
            )
        )
        assert ok.mean() > min_valid, rows[-1]
        # measured: median 0.04 px, bias 0.02 px, p90 0.14 px (without the window-cost
        # sub-pixel step the bias was 0.15 px: pixel locking on a nearly flat scene)
        assert np.median(np.abs(e)) < 0.08 * px and abs(np.median(e)) < 0.05 * px, rows[-1]
        assert np.percentile(np.abs(e), 90) < 0.3 * px, rows[-1]
    for r in rows:
        name, valid, med, bias, p90, px_mm = r
        print(
            f"{name} valid {valid:.2f}, |e| median {med:.1f} mm, bias {bias:.1f} mm, "
            f"p90 {p90:.1f} mm (1 px = {px_mm:.0f} mm)"
        )
