"""The whole system, end to end: launch/pel_scan.toml at the small scale, in real processes,
from the simulated drives to the descent, scored against the simulation's truth."""

from __future__ import annotations

import json
import signal
from pathlib import Path

import numpy as np
import pytest

from nodes.fusion.__main__ import PARAMS as FUSION_PARAMS
from nodes.fusion.metrics import dem_metrics
from nodes.lib.geotiff import read_raster

from .runs import Run, free_port

N_FRAMES = 4
SMALL = ("scale=small", f"n_frames={N_FRAMES}", "frame_size=256", "nav_frames=30")


def live_small_run(request, tmp_path_factory, name: str) -> Path:
    """The out folder of this session's live small run (the ``finished`` fixture) when it
    ran, else of a new run of the same arguments in a temporary folder named ``name``."""
    out = getattr(request.config, "_regolab_live_small", None)
    if out is None:
        out = tmp_path_factory.mktemp(name)
        run = Run(
            "launch/pel_scan.toml", out / ".run", f"out={out}", f"can_port={free_port()}", *SMALL
        )
        try:
            assert run.wait(600) == 0, run.tail()
        finally:
            run.kill()
    return out


@pytest.fixture(scope="module")
def finished(tmp_path_factory, request):
    out = tmp_path_factory.mktemp("pel")
    run = Run("launch/pel_scan.toml", out / ".run", f"out={out}", f"can_port={free_port()}", *SMALL)
    try:
        rc = run.wait(600)
    finally:
        run.kill()
    if rc == 0:
        request.config._regolab_live_small = out  # test_replay.py compares its replay with it
    return out, run, rc


def test_the_run_ends_by_itself_with_status_0_and_leaves_no_process(finished):
    out, run, rc = finished
    assert rc == 0, run.tail()
    assert run.alive() == []
    assert len(run.pids) >= 12  # hub, testbed, report, 2 drives, fusion, 2 matchers, ...


def test_final_dem_matches_the_truth_and_beats_the_preview(finished):
    out, run, _ = finished
    truth = read_raster(out / "truth" / "height.tif")
    final = dem_metrics(read_raster(out / "dem" / "pel_dem.tif"), truth)
    preview = dem_metrics(read_raster(out / "dem" / "pel_dem_preview.tif"), truth)
    assert final["coverage"] > 0.99
    # this scale's figures on other seeds: README, "Reprocessing a record"
    assert final["rmse_plane"] < 2.5e-3, final
    assert final["rmse_plane"] < 0.7 * preview["rmse_plane"], (final, preview)


def test_the_final_dem_is_refined_on_every_frame_of_the_scan(finished):
    out, _, _ = finished
    tags = read_raster(out / "dem" / "pel_dem.tif").tags
    frames = json.loads((out / "truth" / "poses.json").read_text())
    # the frames came with the depth maps, through the messages or the depth files
    assert int(tags["refined_on_frames"]) == len(frames), tags
    assert int(tags["refine_passes"]) == FUSION_PARAMS["refine_passes"].default, tags


def test_refined_poses_are_closer_to_the_truth_than_the_nominal_ones(finished):
    out, _, _ = finished
    rep = json.loads((out / "report.json").read_text())
    o = rep["orientation"]
    truth = json.loads((out / "truth" / "poses.json").read_text())
    refined = json.loads((out / "poses" / "refined.json").read_text())
    assert set(refined) == set(truth)
    for frame in refined.values():
        R = np.asarray(frame["R"])
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)
    assert o["refined"]["centre_rms_mm"] < o["preview"]["centre_rms_mm"]
    assert o["refined"]["rot_rms_deg"] < o["preview"]["rot_rms_deg"]


def test_tiles_descent_and_report_are_written(finished):
    out, _, _ = finished
    index = json.loads((out / "tiles" / "index.json").read_text())
    res = sorted({t["resolution"] for t in index["tiles"]})
    assert res[0] == pytest.approx(0.3, rel=0.05) and res[-1] >= 10
    frames = sorted((out / "descent").glob("0*.png"))
    assert len(frames) == N_FRAMES
    poses = json.loads((out / "descent" / "poses.json").read_text())
    assert len(poses if isinstance(poses, list) else poses.get("frames", poses)) == N_FRAMES
    rep = json.loads((out / "report.json").read_text())
    assert set(rep["dem"]) == {"pel_dem_preview", "pel_dem"}
    r = rep["resolution"]  # issue #14: the transfer and the features in every run
    assert 6.0 <= r["half_transfer_mm"] <= 200.0 and r["n_stones"] + r["n_craters"] >= 1, r
    assert (out / r["features_file"]).is_file() and (out / "truth" / "features.json").is_file()
    assert "descent" in rep["timings_s"] and (out / "report.html").is_file()
    assert not list(out.rglob("*.part*")), "a half-written file is left"


def test_ctrl_c_mid_run_stops_everything_and_leaves_no_half_file(tmp_path):
    out = tmp_path / "pel"
    run = Run(
        "launch/pel_scan.toml", tmp_path / "run", f"out={out}", f"can_port={free_port()}", *SMALL
    )
    try:
        run.wait_for("preview cam", 300)  # the stereo pass is running
        run.signal(signal.SIGINT)
        rc = run.wait(60)
    finally:
        run.kill()
    assert rc != 0
    assert run.alive() == []
    assert not list(out.rglob("*.part*")), list(out.rglob("*.part*"))
    for tif in out.rglob("*.tif"):  # what was written stays readable
        read_raster(tif)
