"""Fusion on the simulated testbed: true depth maps (+ noise, outliers) of sim.scenario,
fused from the true poses (final) and from the nominal poses (preview), against the truth."""

import numpy as np
import pytest

from nodes.fusion import synthetic as S
from nodes.fusion.dem import DemGrid, MedianAccumulator, ortho_heights
from nodes.fusion.metrics import dem_metrics

scenario = pytest.importorskip("sim.scenario")


@pytest.fixture(scope="module")
def fused():
    sc = scenario.Scenario(model=3, seed=1, scale="small")
    grid = DemGrid.from_dict(sc.plan.dem_grid)
    acc = {"final": MedianAccumulator(grid), "preview": MedianAccumulator(grid)}
    n = 0
    for k, x in enumerate(sc.plan.stations):
        for cam in sc.rig.cameras:
            h = cam.half()  # the matcher's grid: half resolution, no dist
            R, C = sc.true_pose(k, cam.name, x)
            d = sc.true_depth(h.K, np.zeros(5), R, C, h.width, h.height)
            d = S.corrupt(d, 0.0005, 0.01, seed=n, invalid_fraction=0.02)
            n += 1
            acc["final"].add_window(*ortho_heights(d, h.K, R, C, grid))
            Rn, Cn = sc.nominal_pose(cam.name, x)
            acc["preview"].add_window(*ortho_heights(d, h.K, Rn, Cn, grid))
    return sc.truth_dem(), {q: a.fused() for q, a in acc.items()}, grid


def test_final_dem_against_sim_truth(fused):
    truth, f, grid = fused
    m = dem_metrics(f["final"].height, truth, None, f["final"].filled, f["final"].edges, grid.res)
    assert m["coverage"] == 1.0 and m["filled_fraction"] <= 0.02
    assert m["rmse"] <= 1.5e-3 and m["rmse_plane"] <= 1.5e-3
    assert m["median_abs_plane"] <= 0.5e-3
    assert m["seam_ratio"] <= 1.2


def test_preview_from_nominal_poses_is_worse(fused):
    truth, f, grid = fused
    final = dem_metrics(f["final"].height, truth, res=grid.res)
    preview = dem_metrics(f["preview"].height, truth, res=grid.res)
    # the beam's perturbations shift and tilt the preview: worse before the plane removal
    assert preview["rmse"] > 2 * final["rmse"]
    assert preview["rmse_plane"] > final["rmse_plane"]
