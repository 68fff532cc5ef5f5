"""``pel_scan.toml resolution=full`` at the small scale: the cameras' full-resolution gray
(edge-aware demosaic) matched into a DEM of half the cell, scored against the same truth as
the half-resolution run of test_pel_scan.py (its live run when this session made it)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from nodes.lib.depth_files import pair_files, read_depth_file
from nodes.lib.geotiff import read_raster
from nodes.lib.run_folder import RunFolder

from .runs import Run, free_port
from .test_pel_scan import live_small_run

pytestmark = pytest.mark.timeout(900)

ARGS = ("scale=small", "n_frames=4", "frame_size=256", "nav_frames=0", "record=false")


@pytest.fixture(scope="module")
def runs(tmp_path_factory, request):
    half = live_small_run(request, tmp_path_factory, "pel_half")
    full = tmp_path_factory.mktemp("pel_full")
    run = Run(
        "launch/pel_scan.toml",
        full / ".run",
        f"out={full}",
        f"can_port={free_port()}",
        "resolution=full",
        *ARGS,
    )
    try:
        assert run.wait(600) == 0, run.tail()
    finally:
        run.kill()
    return RunFolder(half), RunFolder(full)


def test_the_full_resolution_run_matches_full_frames_into_a_dem_of_half_the_cell(runs):
    half, full = runs
    plan_h = json.loads(half.plan.read_text())["dem_grid"]
    plan_f = json.loads(full.plan.read_text())["dem_grid"]
    assert plan_h["res"] == pytest.approx(0.003) and plan_f["res"] == pytest.approx(0.0015)
    dem = read_raster(full.dem_raster("pel_dem"))
    assert dem.res == pytest.approx(0.0015) and dem.data.shape == (plan_f["rows"], plan_f["cols"])
    # the refined depth maps are of the full frames (the camera's focal length), the
    # preview's of the frames binned to half (half of it: it keeps up with the scan)
    cal = json.loads(full.calibration.read_text())
    fx_full = {c["name"]: np.asarray(c["K"])[0][0] for c in cal["cameras"]}
    for pass_id, share in (("refined", 1.0), ("preview", 0.5)):
        files = pair_files(full.depth / pass_id)
        assert files, pass_id
        for path in files.values():
            fields, arrays = read_depth_file(path)
            fx = np.asarray(arrays["K"])[0, 0]
            assert fx == pytest.approx(share * fx_full[fields["camera"]], rel=0.05), pass_id


def test_the_full_resolution_dem_keeps_finer_relief_than_the_half(runs):
    """Against the same truth (the same model and seed): a shorter half-transfer wavelength,
    no larger an error."""
    half, full = runs
    rh = json.loads(half.report.read_text())
    rf = json.loads(full.report.read_text())
    h, f = rh["resolution"]["half_transfer_mm"], rf["resolution"]["half_transfer_mm"]
    assert f < 0.8 * h, (f, h)
    eh, ef = rh["dem"]["pel_dem"]["rmse_plane"], rf["dem"]["pel_dem"]["rmse_plane"]
    assert ef <= eh, (ef, eh)
    assert rf["resolution"]["stone_recall"] >= rh["resolution"]["stone_recall"]
