"""Reliability of the whole chain (issue #9), in real processes on launch/pel_scan.toml at the
small scale: killed nodes respawn and nothing is lost, bad messages are logged and survived,
a missing calibration and a full disk end with a clear error and readable files."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import numpy as np
import pytest

from messages import encode
from nodes.fusion.metrics import dem_metrics
from nodes.lib import depth_files as df
from nodes.lib.geotiff import read_raster

from .runs import Run, free_port

SMALL = ("scale=small", "n_frames=4", "frame_size=256", "nav_frames=0")
INJECTED = "injected/0-1"


def launch(out, run_dir, *sets):
    return Run(
        "launch/pel_scan.toml", run_dir, f"out={out}", f"can_port={free_port()}", *SMALL, sets=sets
    )


def inject_malformed(run_dir) -> None:
    """Three bad messages on stereo/depth, as a broken or hostile publisher would send them."""
    from nodes.runtime import Publisher

    pub = Publisher(run_dir, "stereo/depth", "lossless", node="test-inject")
    try:
        assert pub.wait_for_subscribers(3, timeout=60), "fusion, scheduler, report not connected"
        pub.send_frames([b"\x93 not a message"])  # garbage
        d = np.ones((20, 30), np.float32)
        fields = {
            "pair_id": INJECTED,
            "pass_id": "preview",
            "frame_id": "0/cam0",
            "camera": "cam0",
            "min_disparity": 0,
            "n_disparities": 32,
            "valid_fraction": 1.0,
            "compute_s": 0.0,
        }
        good = {
            "depth": d,
            "valid": np.ones_like(d, bool),
            "R": np.eye(3),
            "C": np.zeros(3),
            "K": np.eye(3),
            "dist": np.zeros(5),
        }
        pub.send_frames(encode("depth_map", fields, {**good, "K": np.eye(2)}))  # K is 2x2
        frames = encode("depth_map", fields, good)
        pub.send_frames([frames[0], bytes(memoryview(frames[1]))[:17], *frames[2:]])  # truncated
    finally:
        pub.close()


@pytest.fixture(scope="module")
def disturbed(tmp_path_factory):
    """One run, disturbed while the preview pass is running: a matcher replica stopped while
    it holds a job and then SIGKILLed, malformed messages injected, the fusion node SIGKILLed;
    and the fusion node SIGKILLed again once the final pass is announced. Every node respawns
    where the launch file says so."""
    out = tmp_path_factory.mktemp("disturbed")
    # the run does not wait for the preview pass (the descent ends it): the lost job must be
    # re-sent well before, hence a short re-send timeout (jobs take < 1 s here)
    run = launch(out, out / ".run", "stereo_scheduler.timeout_s=5")
    try:
        run.wait_for("stereo.0 | INFO preview", 300)
        victim = run.node_pid("stereo.0")
        # stopped, it still holds its credit for the next job; the job it then gets is lost
        # with it, and only the scheduler's re-send after timeout_s brings it back
        os.kill(victim, signal.SIGSTOP)
        n1 = run.count("stereo.1 | INFO preview")
        run.wait_for_count("stereo.1 | INFO preview", n1 + 2, 120)
        os.kill(victim, signal.SIGKILL)
        inject_malformed(run.run_dir)
        run.wait_for(f"depth map {INJECTED} of pass preview refused", 60)
        n_maps = run.count("| INFO preview")
        fusion = run.node_pid("fusion")
        os.kill(fusion, signal.SIGKILL)
        run.wait_for("re-sending 1 unanswered job", 120)
        # and again once the final pass is announced: while it fuses or blends the final DEM
        run.wait_for("stereo_scheduler | INFO pass refined complete", 300)
        fusion2 = run.node_pid("fusion", other_than=fusion)
        os.kill(fusion2, signal.SIGKILL)
        rc = run.wait(400)
    finally:
        run.kill()
    return (
        out,
        run,
        rc,
        {"victim": victim, "fusion": (fusion, fusion2), "maps_before_fusion_kill": n_maps},
    )


def inputs(out) -> dict:
    return json.loads((out / "dem" / "pel_dem_inputs.json").read_text())["passes"]


def announced(out, pass_id) -> list[str]:
    return df.read_pass_complete(out / "depth" / pass_id / df.PASS_FILE)["pair_ids"]


def test_disturbed_run_completes_with_an_accurate_dem_and_no_process_left(disturbed):
    out, run, rc, _ = disturbed
    assert rc == 0, run.tail()
    assert run.alive() == []
    truth = read_raster(out / "truth" / "height.tif")
    final = dem_metrics(read_raster(out / "dem" / "pel_dem.tif"), truth)
    assert final["coverage"] > 0.99 and final["rmse_plane"] < 2.5e-3, final
    assert (out / "report.json").is_file() and (out / "tiles" / "index.json").is_file()
    assert len(list((out / "descent").glob("0*.png"))) == 4
    assert not list(out.rglob("*.part*")), "a half-written file is left"


def test_killed_replica_respawns_and_its_lost_job_is_sent_again(disturbed):
    out, run, rc, info = disturbed
    assert rc == 0, run.tail()
    assert run.count("respawning stereo.0") >= 1, run.tail()
    assert not any(p == info["victim"] for p in run.alive())
    # the job the stopped replica held was re-sent to a live one
    assert run.count("re-sending") >= 1, run.tail()
    rec = inputs(out)
    for pass_id in ("preview", "refined"):
        ids = rec[pass_id]["pair_ids"]
        assert len(ids) == len(set(ids)), f"{pass_id}: a depth map fused twice"
        assert sorted(ids) == announced(out, pass_id), pass_id
        assert rec[pass_id]["n_fused"] == rec[pass_id]["n_expected"] == len(ids)
    stem = {"preview": "pel_dem_preview", "refined": "pel_dem"}
    for pass_id, name in stem.items():
        dem = read_raster(out / "dem" / f"{name}.tif")
        assert int(dem.tags["n_fused"]) == len(announced(out, pass_id)), pass_id


def test_killed_fusion_catches_up_from_the_depth_files(disturbed):
    out, run, rc, info = disturbed
    assert rc == 0, run.tail()
    assert run.count("respawning fusion") >= 2, run.tail()
    assert info["fusion"][0] != info["fusion"][1]
    assert info["maps_before_fusion_kill"] >= 3
    pre = inputs(out)["preview"]
    # what the dead fusion had in memory came back from the files, each once
    assert pre["from_files"] >= 1, pre
    assert sorted(pre["pair_ids"]) == announced(out, "preview")
    truth = read_raster(out / "truth" / "height.tif")
    preview = dem_metrics(read_raster(out / "dem" / "pel_dem_preview.tif"), truth)
    assert preview["coverage"] > 0.99, preview
    # killed again at the final pass: the frames of its maps fused before came back from
    # the files too, and the final DEM is refined on every frame of the scan
    frames = json.loads((out / "truth" / "poses.json").read_text())
    final = read_raster(out / "dem" / "pel_dem.tif")
    assert int(final.tags["refined_on_frames"]) == len(frames), final.tags


def test_malformed_messages_are_logged_and_survived(disturbed):
    out, run, rc, _ = disturbed
    assert rc == 0, run.tail()
    for node in ("fusion", "stereo_scheduler", "report"):
        bad = [
            ln
            for ln in run.lines
            if ln.strip().startswith(f"{node} | ERROR dropped a bad message on stereo/depth")
        ]
        assert any("msgpack" in ln for ln in bad), (node, bad)
        assert any("array 'depth'" in ln and "needs 2400 bytes" in ln for ln in bad), (node, bad)
    refused = [ln for ln in run.lines if f"depth map {INJECTED} of pass preview refused" in ln]
    assert refused and "3x3" in refused[0], refused
    assert INJECTED not in inputs(out)["preview"]["pair_ids"]


def test_missing_calibration_file_stops_the_launch_with_its_name(tmp_path):
    out = tmp_path / "pel"
    run = launch(out, tmp_path / "run", "orientation.calibration=/nonexistent/calibration.json")
    try:
        rc = run.wait(180)
    finally:
        run.kill()
    assert rc != 0
    err = [ln for ln in run.lines if "launch | ERROR" in ln]
    assert err and "orientation" in err[0] and "/nonexistent/calibration.json" in err[0], run.tail()
    assert "not found" in err[0]
    assert run.alive() == []


def readable(path) -> None:
    """Opens ``path`` the way its consumer does (raises if it is half-written)."""
    import cv2

    if path.suffix == ".tif":
        read_raster(path)
    elif path.suffix == ".json":
        json.loads(path.read_text())
    elif path.suffix == ".npz":
        df.read_depth_file(path)
    elif path.suffix == ".png":
        assert cv2.imread(str(path), cv2.IMREAD_UNCHANGED) is not None, path


@pytest.fixture
def small_disk(tmp_path, request):
    mnt = tmp_path / "out"
    mnt.mkdir()
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={request.param}", "tmpfs", str(mnt)],
        capture_output=True,
        text=True,
    )
    if r.returncode != 0:
        pytest.skip(f"cannot mount a {request.param} tmpfs here: {r.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


# 2m: the testbed cannot write the truth, the launch ends by itself; 10m: the truth fits
# (8 MB) and the disk fills during the stereo passes, the operator then stops the run
@pytest.mark.parametrize("small_disk", ["2m", "10m"], indirect=True)
def test_full_disk_names_the_file_and_leaves_only_complete_files(small_disk, tmp_path):
    out = small_disk
    run = launch(out, tmp_path / "run")
    try:
        hits = []
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            ended = run.proc.poll() is not None
            time.sleep(0.5 if ended else 0.2)  # the last lines of an ended launch
            hits = [
                ln
                for ln in list(run.lines)
                if "ERROR" in ln and str(out) in ln and "no space left on device" in ln.lower()
            ]
            if hits or ended:
                break
        assert hits, "no error naming a file and the full disk:\n" + run.tail()
        line = hits[0]
        if run.proc.poll() is None:
            run.signal(signal.SIGINT)
        rc = run.wait(120)
    finally:
        run.kill()
    assert rc != 0
    assert run.alive() == []
    named = line.split(str(out), 1)[1].split()[0].strip(":;,()'\"")
    assert named, line
    assert not list(out.rglob("*.part*")), list(out.rglob("*.part*"))
    files = [p for p in out.rglob("*") if p.is_file()]
    assert files, "nothing was written before the disk was full"
    for p in files:
        readable(p)
