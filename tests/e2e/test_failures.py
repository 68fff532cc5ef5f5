"""No bad input hangs a run (issue #20), in real processes on launch/pel_scan.toml at the small
scale: work a stage cannot do is answered with its reason, not sent again when the failure
would repeat, reported, and either skipped (the pass completes without it) or, above the
stage's ``max_failed_fraction``, the end of the run with exit 1 naming it; a stage that makes
no progress for ``stall_timeout`` ends the run too. No process is left behind."""

from __future__ import annotations

import json
import os
import signal

import pytest

from nodes.fusion.metrics import dem_metrics
from nodes.lib.geotiff import read_raster

from .runs import Run, free_port

# a stage that stops making progress ends the run after this (the runs here take 1-3 min)
SMALL = ("scale=small", "n_frames=4", "frame_size=256", "stall_timeout=120", "nav_frames=0")
N_PAIRS = 14  # a pass at the small scale: 2 cameras x 7 along-track pairs
pytestmark = pytest.mark.timeout(600)  # a loaded machine: each run is bounded below this


def launch(out, *args, sets=()):
    return Run(
        "launch/pel_scan.toml",
        out / ".run",
        f"out={out}",
        f"can_port={free_port()}",
        *SMALL,
        *args,
        sets=sets,
    )


def ended(run, timeout: float) -> int:
    """The run's exit status; killed (and failed) when not ended within ``timeout`` s."""
    try:
        return run.wait(timeout)
    finally:
        run.kill()


def report(out) -> dict:
    return json.loads((out / "report.json").read_text())


def test_pairs_that_cannot_match_end_the_run_once_each_with_the_reason(tmp_path):
    # the case: every pair's disparity range exceeds the limit
    out = tmp_path / "pel"
    run = launch(out, sets=("stereo.max_disparities=16",))
    assert ended(run, 280) == 1, run.tail()
    assert run.alive() == []
    line = [ln for ln in run.lines if "launch | ERROR stereo_scheduler ended the run" in ln]
    assert line and f"stereo pass preview: {N_PAIRS} of {N_PAIRS} failed" in line[0], run.tail()
    assert "exceeds max_disparities 16" in line[0]
    # a failure that would repeat is not sent again: each pair once
    assert run.count("re-sending") == 0, run.tail()
    given_up = [ln for ln in run.lines if "given up after 1 attempt(s)" in ln]
    assert len(given_up) == N_PAIRS, given_up
    rep = report(out)
    fails = rep["failures"]
    assert len(fails) == N_PAIRS and len({f["item"] for f in fails}) == N_PAIRS
    assert all(
        f["stage"] == "stereo"
        and f["pass_id"] == "preview"
        and f["attempts"] == 1
        and "exceeds max_disparities 16" in f["reason"]
        for f in fails
    ), fails
    assert "stereo pass preview" in rep["ended"]
    assert not (out / "dem" / "pel_dem.tif").exists()
    assert not list(out.rglob("*.part*")), list(out.rglob("*.part*"))


@pytest.fixture(scope="module")
def lossy(tmp_path_factory):
    """One run with two kinds of bad input. Pairs two stations apart need 48 px of disparity,
    one apart 32 px: a limit of 40 fails the first kind (6 of 14 per pass), which a
    max_failed_fraction of 0.5 lets the run go on without. And the depth file of a pair
    fused live is cut short, then the fusion node killed: its respawn finds the file
    unreadable (1 of the 8 maps of the pass, below fusion's 0.25)."""
    out = tmp_path_factory.mktemp("lossy")
    run = launch(
        out, sets=("stereo.max_disparities=40", "stereo_scheduler.max_failed_fraction=0.5")
    )
    try:
        line = run.wait_for("| INFO preview cam0/0-1:", 240)
        run.wait_for_count("| INFO preview ", 3, 120)
        fusion = run.node_pid("fusion")
        os.kill(fusion, signal.SIGSTOP)
        depth = out / "depth" / "preview" / "cam0" / "0-1.npz"
        depth.write_bytes(depth.read_bytes()[:300])
        os.kill(fusion, signal.SIGKILL)
        rc = run.wait(240)
    finally:
        run.kill()
    return out, run, rc, line


def test_a_pass_completes_without_its_failed_pairs(lossy):
    out, run, rc, _ = lossy
    assert rc == 0, run.tail()
    assert run.alive() == []
    rep = report(out)
    fails = [f for f in rep["failures"] if f["stage"] == "stereo"]
    failed = {(f["pass_id"], f["item"]) for f in fails}
    assert len(fails) == len(failed) == 12, fails
    for f in fails:
        a, b = f["item"].split("/")[1].split("-")
        assert int(b) - int(a) == 2 and f["attempts"] == 1 and "48 px" in f["reason"], f
    assert run.count("re-sending") == 0, run.tail()
    inputs = json.loads((out / "dem" / "pel_dem_inputs.json").read_text())["passes"]
    rec = inputs["refined"]
    assert rec["n_fused"] == rec["n_expected"] == N_PAIRS - 6, rec
    for pass_id in ("preview", "refined"):
        assert not {(pass_id, p) for p in inputs[pass_id]["pair_ids"]} & failed
    # what was lost shows in the DEM's figures; the pairs one station apart still cover it
    m = dem_metrics(
        read_raster(out / "dem" / "pel_dem.tif"), read_raster(out / "truth" / "height.tif")
    )
    print(f"final DEM from the pairs one station apart: {m}")
    assert m["coverage"] > 0.95 and m["rmse_plane"] < 3e-3, m
    assert rep["dem"]["pel_dem"]["coverage"] == pytest.approx(m["coverage"])
    assert "ended" not in rep


def test_an_unreadable_depth_file_is_reported_and_its_pass_completes_without_it(lossy):
    out, run, rc, _ = lossy
    assert rc == 0, run.tail()
    assert run.count("respawning fusion") >= 1, run.tail()
    fails = [f for f in report(out)["failures"] if f["stage"] == "fusion"]
    assert [(f["pass_id"], f["item"]) for f in fails] == [("preview", "cam0/0-1")], fails
    assert "0-1.npz is unreadable" in fails[0]["reason"]
    rec = json.loads((out / "dem" / "pel_dem_inputs.json").read_text())["passes"]["preview"]
    assert rec["n_expected"] == N_PAIRS - 6 and rec["n_fused"] == N_PAIRS - 7, rec
    assert "cam0/0-1" not in rec["pair_ids"]
    m = dem_metrics(
        read_raster(out / "dem" / "pel_dem_preview.tif"), read_raster(out / "truth" / "height.tif")
    )
    assert m["coverage"] > 0.95, m


@pytest.mark.slow  # the watchdog in the chain is also shown by the camera test below
def test_a_stage_without_progress_ends_the_run_naming_what_it_waits_for(tmp_path):
    # both matchers stop answering (SIGSTOP: alive, never done) and the scheduler's re-send is
    # far off: only the watchdog can end this run
    out = tmp_path / "pel"
    run = launch(out, "stall_timeout=45", sets=("stereo_scheduler.timeout_s=900",))
    try:
        run.wait_for("| INFO preview", 200)
        stopped = [run.node_pid("stereo.0"), run.node_pid("stereo.1")]
        for pid in stopped:
            os.kill(pid, signal.SIGSTOP)
        rc = run.wait(150)
    finally:
        run.kill()
    assert rc == 1, run.tail()
    assert run.alive() == []
    line = [ln for ln in run.lines if "launch | ERROR stalled:" in ln]
    assert line, run.tail()
    # the scheduler first: it has waited longest (others, the report, may follow it)
    assert "stalled: stereo_scheduler has made no progress for" in line[0], line
    assert "depth map(s) of pass preview" in line[0] and "replica(s) free" in line[0], line
    assert "stalled: stereo_scheduler" in report(out)["ended"]


def test_an_unreadable_tile_ends_the_descent_naming_it(tmp_path):
    from nodes.lander_camera.testset import make_tileset

    index = make_tileset(
        tmp_path / "tiles",
        base="synthetic",
        site_size_m=60.0,
        base10_size_m=1000.0,
        synthetic_size_m=24000.0,
        seed=3,
    )
    site = tmp_path / "tiles" / "site.tif"
    site.write_bytes(site.read_bytes()[:4096])  # cut short
    out = tmp_path / "out"
    run = Run(
        "launch/descent.toml",
        tmp_path / "run",
        f"index={index}",
        f"out={out}",
        "n_frames=2",
        sets=("lander_camera.width=64", "lander_camera.height=64"),
    )
    assert ended(run, 240) == 1, run.tail()
    assert run.alive() == []
    err = [ln for ln in run.lines if "launch | ERROR" in ln]
    assert err and "lander_camera" in err[0] and str(site) in err[0], run.tail()
    fails = json.loads((out / "failures" / "lander_camera.json").read_text())["failures"]
    assert fails[0]["item"] == str(index) and str(site) in fails[0]["reason"], fails
    assert not list((out / "descent").glob("*.png")) if (out / "descent").is_dir() else True


def test_a_camera_that_never_answers_ends_the_run_naming_the_stage_waiting(tmp_path):
    # every capture times out: the camera gives the station up after its retries, the beam
    # holds on the fault, and the chain waits for frames that cannot come
    out = tmp_path / "pel"
    run = launch(out, "stall_timeout=20", sets=("camera.inject_timeouts=100000",))
    assert ended(run, 240) == 1, run.tail()
    assert run.alive() == []
    line = [ln for ln in run.lines if "launch | ERROR stalled:" in ln]
    assert line and "orientation has made no progress for" in line[0], run.tail()
    assert "waiting for the frames of the scan (0 of 10 in)" in line[0], line
    fails = [f for f in report(out)["failures"] if f["stage"] == "camera"]
    assert (
        fails and fails[0]["item"] == "station 0" and "timed out 3 times" in fails[0]["reason"]
    ), fails
