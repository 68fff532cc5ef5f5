"""The navigation evaluation (nodes/lander_camera/navigation.py): the true site's tiles, and
tracking and odometry that measure what they claim."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from nodes.lander_camera.camera import PinholeCamera
from nodes.lander_camera.navigation import (
    FIGURES,
    NAVIGATION_JSON,
    bin_coords,
    evaluate,
    evaluate_run,
    truth_tiles,
)
from nodes.lander_camera.render import Renderer
from nodes.lander_camera.scene import load_scene
from nodes.lander_camera.testset import make_tileset
from nodes.lander_camera.trajectory import descent
from nodes.lib.geotiff import Raster, read_raster, write_raster
from nodes.report.build import build_report


def make_run(run, east_error_m: float):
    """A run folder: a synthetic tile set with its site placed on a bin (x100), the true
    DEM, and the fused one = the truth + ``east_error_m`` on its east half. Returns (index
    document, DEM sample count per side)."""
    make_tileset(
        run / "tiles",
        base="synthetic",
        site_size_m=30.0,
        base10_size_m=600.0,
        synthetic_size_m=6000.0,
        seed=1,
    )
    doc = json.loads((run / "tiles" / "index.json").read_text())
    doc["site"].update({"scale": 100.0, "bin_centre": [1.0, 0.8], "heading_deg": 20.0})
    (run / "tiles" / "index.json").write_text(json.dumps(doc))
    # the DEM: 0.2 m x 0.2 m of bin (20 m on the Moon) at 3 mm around the bin centre
    n = 67
    yy, xx = np.mgrid[0:n, 0:n]
    truth = (0.001 * np.sin(xx / 5.0) * np.cos(yy / 7.0)).astype(np.float32)
    fused = truth + np.where(xx > n // 2, east_error_m, 0.0).astype(np.float32)
    for name, a in (("truth/height.tif", truth), ("dem/pel_dem.tif", fused)):
        (run / name).parent.mkdir(parents=True, exist_ok=True)
        write_raster(run / name, Raster(a, 0.9, 0.9, 0.003, "bin"))
    return doc, n


def test_truth_tiles_put_the_true_terrain_in_the_site(tmp_path):
    """A run whose fused DEM is the truth plus 2 mm on its east half: the true site tile
    is the fused one minus 0.2 m (x100) there, unchanged elsewhere, the other tiles the run's."""
    run = tmp_path / "run"
    doc, n = make_run(run, 0.002)
    idx = truth_tiles(run, tmp_path / "truth_tiles")
    new = json.loads(idx.read_text())
    site_t = next(t for t in new["tiles"] if t["priority"] == 2)
    before = read_raster(run / "tiles" / "site.tif")
    after = read_raster(tmp_path / "truth_tiles" / site_t["path"])
    xs, ys = before.cell_centres()
    X, Y = np.meshgrid(xs, ys)
    bx, by = bin_coords(doc["site"], X, Y)
    d = after.data - before.data
    inside = (bx > 0.9 + 0.01) & (bx < 0.9 + 0.19) & (by < 0.9 - 0.01) & (by > 0.9 - 0.19)
    east = inside & (bx > 0.9 + 0.003 * (n // 2 + 2))
    west = inside & (bx < 0.9 + 0.003 * (n // 2 - 2))
    assert east.sum() > 100 and west.sum() > 100
    assert np.abs(d[east] + 0.2).max() < 1e-4 and np.abs(d[west]).max() < 1e-4
    outside = (bx < 0.89) | (bx > 1.11) | (by > 0.91) | (by < 0.69)
    assert np.abs(d[outside]).max() == 0.0
    assert all(t["path"].startswith(str(run)) for t in new["tiles"] if t["priority"] != 2)


def test_truth_tiles_of_a_run_folder_given_relative_to_the_working_folder(tmp_path, monkeypatch):
    """``make demo`` names its run folder ``out/pel``: the true site's index, written
    elsewhere, still finds the run's other tiles (it read them against its own folder)."""
    make_run(tmp_path / "out" / "pel", 0.001)
    monkeypatch.chdir(tmp_path)
    idx = truth_tiles(Path("out/pel"), Path("out/pel/navigation/truth_tiles"))
    for t in json.loads(idx.read_text())["tiles"]:
        assert (idx.parent / t["path"]).is_file(), t["path"]
    assert load_scene(idx, 135.0, 15.0).site["scale"] == 100.0


def test_tracking_and_odometry_follow_a_descent(tmp_path):
    """On a textured site the KLT tracks last frames and the odometry stays within a few
    per cent of the path; the same frames against the poses reversed drift far off."""
    idx = make_tileset(
        tmp_path,
        base="synthetic",
        site_size_m=120.0,
        base10_size_m=1000.0,
        synthetic_size_m=6000.0,
        seed=2,
    )
    s = load_scene(idx, 135.0, 15.0)
    site = np.array([s.site["x"], s.site["y"], 0.0])
    site[2] = float(s.height(site[0], site[1]))
    poses = descent(site, 16, 120.0, h_end=40.0, offset_m=30.0)
    cam = PinholeCamera.from_fov(256, 256, 50.0)
    r = Renderer(s, cam)
    frames = [r.render(q.R, q.C, q.t).image for q in poses]
    got = evaluate(frames, cam.K, poses)
    assert (
        got["klt_tracks"] > 1000 and got["klt_mean_length"] > 3.0 and got["orb_matches_mean"] > 50
    )
    assert got["rotation_err_deg_median"] < 2.0 and got["end_position_drift_pct"] < 15.0, got
    assert got["relative_drift_pct"] < 15.0, got
    wrong = evaluate(frames[::-1], cam.K, poses)
    assert wrong["end_position_drift_pct"] > 3 * got["end_position_drift_pct"], wrong
    assert wrong["relative_drift_pct"] > 3 * got["relative_drift_pct"], wrong


def test_relative_drift_is_the_stretches_error_over_their_path():
    """KITTI's relative translation error: a track that is the truth gives 0; on a straight
    path, one whose every step is 10 % too long gives 10 % on every stretch (a winding one
    less: the stretch's displacement is shorter than its path); one that is the truth rotated
    as a whole about the start (a heading error made once) gives 0 too, for the stretches
    are measured each in its own first camera's frame."""
    from types import SimpleNamespace

    from nodes.lander_camera.navigation import relative_drift_pct

    rng = np.random.default_rng(3)
    C = np.cumsum(rng.normal(0.0, 1.0, (41, 3)), axis=0)
    R = [np.eye(3)] * 41
    poses = [SimpleNamespace(R=r, C=c) for r, c in zip(R, C, strict=True)]
    assert relative_drift_pct([(r, c) for r, c in zip(R, C, strict=True)], poses) == 0.0
    line = np.outer(np.cumsum(rng.uniform(0.1, 2.0, 41)), [0.6, 0.0, -0.8])
    straight = [SimpleNamespace(R=r, C=c) for r, c in zip(R, line, strict=True)]
    longer = line[0] + 1.1 * (line - line[0])
    got = relative_drift_pct([(r, c) for r, c in zip(R, longer, strict=True)], straight)
    assert abs(got - 10.0) < 1e-9
    winding = relative_drift_pct(
        [(r, C[0] + 1.1 * (c - C[0])) for r, c in zip(R, C, strict=True)], poses
    )
    assert 0.0 < winding < 10.0
    a = np.radians(30.0)
    Q = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    turned = [(r @ Q.T, C[0] + Q @ (c - C[0])) for r, c in zip(R, C, strict=True)]
    assert relative_drift_pct(turned, poses) < 1e-9


def test_a_runs_navigation_check_is_in_its_report(tmp_path):
    """A run whose fused DEM is the truth: both renderings are the same frames, so every
    figure of the fused site is the truth's (ratio 1, target met); its report carries the
    figures, the target row and the picture. A navigation.json that cannot be read is
    reported as such, the rest of the report still written."""
    run = tmp_path / "run"
    make_run(run, 0.0)
    res = evaluate_run(run, frames=6, size=192, h0=40.0)
    doc = json.loads((run / NAVIGATION_JSON).read_text())
    assert doc["fused"]["klt_tracks"] > 0 and doc["fused"]["orb_matches_mean"] > 0
    assert doc["ratio"] == {k: 1.0 for k in FIGURES} and doc["worst_deviation_pct"] == 0.0
    assert len(doc["fused"]["klt_alive"]) == 5 and res["altitudes_m"][0] > res["altitudes_m"][-1]
    rep = build_report(run)
    assert rep["navigation"]["worst_deviation_pct"] == 0.0
    row = next(r for r in rep["targets"] if r["what"].startswith("navigation"))
    assert row["pass"] and row["value"] == 0.0
    pic = run / rep["pictures"]["navigation: the fused site against the true one"]
    assert pic.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the same frames side by side: a row per altitude, fused and true halves alike (the
    # fused DEM is the truth here), and not blank
    sheet = cv2.imread(
        str(
            run
            / rep["pictures"]["navigation: the same frames on the fused site and on the true one"]
        ),
        cv2.IMREAD_GRAYSCALE,
    )
    gap = 192 // 64
    assert sheet.shape == (4 * 192 + 3 * gap, 2 * 192 + gap)
    left, right = sheet[30:192, :192].astype(float), sheet[30:192, 192 + gap :].astype(float)
    assert left.std() > 5 and np.abs(left - right).mean() < 1.0
    assert "Navigation on the fused site" in (run / "report.html").read_text()
    (run / NAVIGATION_JSON).write_text('{"ratio": ')
    rep = build_report(run)
    assert "navigation.json" in rep["navigation"]["error"]
    assert not any(r["what"].startswith("navigation") for r in rep["targets"])
