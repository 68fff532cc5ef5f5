"""Truth of the scenario: perturbations, landing sites, truth files, seeding."""

import json

import cv2
import numpy as np
import pytest

from nodes.lib.calibration import load_calibration
from nodes.lib.geotiff import read_raster
from nodes.lib.scan_plan import load_plan
from sim.rig import make_perturbations, make_rig
from sim.scenario import Scenario


def test_perturbation_statistics():
    rig, _ = make_rig("full", seed=3)
    ps = make_perturbations(3000, rig, seed=3, sigma_t=0.002, sigma_r_deg=0.02)
    t = np.array([p.t for p in ps])
    r = np.degrees(np.array([cv2.Rodrigues(p.R)[0].ravel() for p in ps]))
    assert np.abs(t.mean(0)).max() < 2e-4
    assert t.std(0) == pytest.approx([0.002] * 3, rel=0.08)
    assert r.std(0) == pytest.approx([0.02] * 3, rel=0.08)
    # seeded: the same seed gives the same errors, another seed others
    again = make_perturbations(5, rig, seed=3)
    assert np.array_equal(again[4].t, ps[4].t)
    assert not np.array_equal(make_perturbations(5, rig, seed=4)[4].t, ps[4].t)


def test_true_pose_differs_from_nominal_by_the_beam_error(sc3):
    for k, x in enumerate(sc3.plan.stations):
        for cam in sc3.rig.cameras:
            R, C = sc3.true_pose(k, cam.name, x)
            Rn, Cn = sc3.nominal_pose(cam.name, x)
            dC = np.linalg.norm(C - Cn)
            ang = np.degrees(np.linalg.norm(cv2.Rodrigues(R @ Rn.T)[0]))
            assert 1e-5 < dC < 0.015 and 1e-5 < ang < 0.12
    # a skewed beam (the two axes apart) yaws the cameras
    R0, _ = sc3.true_pose(0, "cam0", [0.3, 0.3])
    R1, _ = sc3.true_pose(0, "cam0", [0.3, 0.301])
    yaw = np.degrees(np.linalg.norm(cv2.Rodrigues(R1 @ R0.T)[0]))
    assert yaw == pytest.approx(np.degrees(0.001 / sc3.plan.bin_width), rel=1e-3)
    # the camera nearer the axis that is ahead moves ahead with it
    dx = []
    for xm in ([0.3, 0.3], [0.3, 0.301]):
        c0, c1 = (sc3.true_pose(0, c, xm)[1] for c in ("cam0", "cam1"))
        dx.append(c1[0] - c0[0])
    dy = sc3.rig.cameras[1].C_beam[1] - sc3.rig.cameras[0].C_beam[1]
    assert dx[1] - dx[0] == pytest.approx(0.001 * dy / sc3.plan.bin_width, rel=1e-3)


@pytest.mark.parametrize("model", [2, 3, 4, 5])
def test_landing_sites_are_flat_and_clear(model):
    sc = sc3_ = Scenario(model=model, seed=2, scale="small")
    t = sc3_.terrain
    assert t.landing_sites, "every model but the plane has a landing site"
    xs, ys = t.coords()
    for s in t.landing_sites:
        inside = s.rho(xs[None, :], ys[:, None]) < 1.0
        h = t.height[inside]
        assert h.std() < 5e-4 and np.ptp(h) < 3e-3  # sand grains only
        assert abs(np.median(h) - s.height) < 5e-4
        o = s.outline()
        assert np.allclose(s.rho(o[:, 0], o[:, 1]), 1.0)
    assert sc.terrain.height.std() > 0.002  # the rest is not flat


def test_terrain_is_seeded():
    a = Scenario(model=2, seed=5, scale="small").terrain
    b = Scenario(model=2, seed=5, scale="small").terrain
    c = Scenario(model=2, seed=6, scale="small").terrain
    assert np.array_equal(a.height, b.height) and np.array_equal(a.albedo, b.albedo)
    assert not np.array_equal(a.height, c.height)


def test_setup_and_truth_files(sc3, tmp_path):
    sc3.write_setup(tmp_path)
    sc3.write_truth(tmp_path)
    rig = load_calibration(tmp_path / "setup/calibration.json")
    assert rig.names == sc3.rig.names
    plan = load_plan(tmp_path / "setup/plan.json")
    g = plan.dem_grid
    dem = read_raster(tmp_path / "truth/height.tif")
    assert dem.shape == (g.rows, g.cols) and dem.res == pytest.approx(g.res)
    assert (dem.x0, dem.y_top) == pytest.approx((g.x0, g.y_top))
    xc, yc = dem.cell_centres()
    ua = plan.usable_area
    inside = ((xc >= ua[0]) & (xc <= ua[2]))[None, :] & ((yc >= ua[1]) & (yc <= ua[3]))[:, None]
    assert np.isnan(dem.data[~inside]).all() and np.isfinite(dem.data[inside]).all()
    r, c = 17, 40
    assert dem.data[r, c] == pytest.approx(float(sc3.terrain.height_at(xc[c], yc[r])), abs=1e-6)
    fine = read_raster(tmp_path / "truth/height_fine.tif")
    fx, fy = fine.cell_centres()
    assert fine.data[5, 7] == pytest.approx(float(sc3.terrain.height_at(fx[7], fy[5])), abs=1e-6)
    poses = json.loads((tmp_path / "truth/poses.json").read_text())
    assert len(poses) == len(plan.stations) * len(rig.cameras)
    R, C = sc3.true_pose(3, "cam1")
    assert np.allclose(poses["3/cam1"]["R"], R) and np.allclose(poses["3/cam1"]["C"], C)
    sites = json.loads((tmp_path / "truth/landing_sites.json").read_text())["sites"]
    assert len(sites) == len(sc3.terrain.landing_sites) and len(sites[0]["outline"]) >= 32


def test_terrain_cache_gives_the_same_scenario(tmp_path):
    a = Scenario(model=1, seed=7, scale="small", cache_dir=tmp_path)
    fa = a.render("cam1", 0)["bayer"]
    b = Scenario(model=1, seed=7, scale="small", cache_dir=tmp_path)
    assert len(list(tmp_path.iterdir())) == 1
    assert np.array_equal(np.asarray(b.terrain.height), a.terrain.height)
    assert np.array_equal(b.render("cam1", 0)["bayer"], fa)
    assert b.terrain.landing_sites == a.terrain.landing_sites
    f = b.render("cam1", 0, exposure_us=4000.0)
    assert f["exposure_us"] == 4000.0 and f["bayer"].mean() < 0.7 * fa.mean()


@pytest.mark.parametrize("model", [2, 3, 5])
def test_landing_sites_lie_in_the_usable_area(model):
    sc = Scenario(model=model, seed=1, scale="small")
    ua = sc.plan.usable_area
    for s in sc.terrain.landing_sites:
        o = s.outline()
        assert o[:, 0].min() >= ua[0] and o[:, 0].max() <= ua[2]
        assert o[:, 1].min() >= ua[1] and o[:, 1].max() <= ua[3]
