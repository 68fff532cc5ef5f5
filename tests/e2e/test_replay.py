"""Reprocessing a record, end to end: launch/acquire.toml records a small-scale acquisition
(real drives on a CAN hub, camera, MCAP recorder), then launch/reprocess.toml plays that
record into the processing half of pel_scan.toml (orientation, stereo, fusion, lander camera,
report) in real processes; the result is scored against the acquisition's truth with the
limits of the live run's test (test_pel_scan.py), and compared with a live run of the same
seed when one is at hand."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from messages import decode, encode
from nodes.fusion.metrics import dem_metrics
from nodes.lib.geotiff import read_raster
from nodes.runtime.record import McapRecorder, read_messages

from .runs import ROOT, Run, free_port

N_FRAMES = 4
# as test_pel_scan.py's live run; the navigation check (test_pel_scan_lander.py) left out
SMALL = (f"n_frames={N_FRAMES}", "frame_size=256", "nav_frames=0")


@pytest.fixture(scope="module")
def replayed(tmp_path_factory):
    """(acquisition dir, reprocessed dir, the reprocess Run, its exit status, seconds of each)."""
    base = tmp_path_factory.mktemp("replay")
    acq, out = base / "acq", base / "re"
    t0 = time.monotonic()
    run = Run(
        "launch/acquire.toml",
        base / "run_acq",
        f"out={acq}",
        f"can_port={free_port()}",
        "model=3",
        "seed=1",
        "scale=small",
    )
    try:
        rc = run.wait(300)
    finally:
        run.kill()
    assert rc == 0, run.tail()
    t_acq = time.monotonic() - t0
    t0 = time.monotonic()
    run = Run("launch/reprocess.toml", base / "run_re", f"acq={acq}", f"out={out}", *SMALL)
    try:
        rc = run.wait(400)
    finally:
        run.kill()
    t_re = time.monotonic() - t0
    print(f"\nacquisition {t_acq:.1f} s, reprocessing {t_re:.1f} s")
    return acq, out, run, rc, {"acquire": t_acq, "reprocess": t_re}


def test_reprocessing_ends_by_itself_with_status_0_and_leaves_no_process(replayed):
    _, _, run, rc, _ = replayed
    assert rc == 0, run.tail()
    assert run.alive() == []
    text = "\n".join(run.lines)
    # the whole record went out, in one piece, to subscribers that were all there
    assert "play | INFO played 12 message(s)" in text, run.tail()
    assert "gap on" not in text and "did not take its messages" not in text
    assert "adjusting what came" not in text  # orientation had every frame at "done"


def test_reprocessed_dem_matches_the_acquisitions_truth(replayed):
    acq, out, run, _, _ = replayed
    # the acquisition's set-up and truth, copied: the same files
    for name in (
        "setup/calibration.json",
        "setup/plan.json",
        "truth/height.tif",
        "truth/poses.json",
    ):
        assert (out / name).read_bytes() == (acq / name).read_bytes(), name
    truth = read_raster(acq / "truth" / "height.tif")
    final = dem_metrics(read_raster(out / "dem" / "pel_dem.tif"), truth)
    preview = dem_metrics(read_raster(out / "dem" / "pel_dem_preview.tif"), truth)
    # the limits of the live run (test_pel_scan.py): measured there 1.4 mm after the plane
    assert final["coverage"] > 0.99
    assert final["rmse_plane"] < 2.5e-3, final
    assert final["rmse_plane"] < 0.7 * preview["rmse_plane"], (final, preview)
    inputs = json.loads((out / "dem" / "pel_dem_inputs.json").read_text())
    for p in inputs.values() if isinstance(inputs, dict) else inputs:
        if isinstance(p, dict) and "n_fused" in p:
            assert p["n_fused"] == p["n_expected"] > 0, inputs


def test_report_tiles_and_descent_of_the_replay(replayed):
    acq, out, _, _, _ = replayed
    rep = json.loads((out / "report.json").read_text())
    # every stage, the scan's own from the record's motion/events
    assert {
        "scan started",
        "scan done",
        "stereo preview pass",
        "refined poses",
        "stereo refined pass",
        "final DEM",
        "tiles",
        "descent",
    } <= set(rep["timings_s"]), rep["timings_s"]
    assert set(rep["dem"]) == {"pel_dem_preview", "pel_dem"}
    assert rep["dem"]["pel_dem"]["rmse_plane"] < 2.5e-3
    o = rep["orientation"]
    assert o["refined"]["n_frames"] == o["refined"]["n_truth"] == 10
    assert o["refined"]["centre_rms_mm"] < o["preview"]["centre_rms_mm"]
    assert o["refined"]["rot_rms_deg"] < o["preview"]["rot_rms_deg"]
    index = json.loads((out / "tiles" / "index.json").read_text())
    assert sorted({t["resolution"] for t in index["tiles"]})[0] == pytest.approx(0.3, rel=0.05)
    assert len(sorted((out / "descent").glob("0*.png"))) == N_FRAMES
    assert rep["descent"]["n_frames"] == N_FRAMES and (out / "report.html").is_file()
    assert not list(out.rglob("*.part*")), "a half-written file is left"
    # the record is read, not changed
    assert (acq / "acquire.mcap").is_file() and not (out / "acquire.mcap").exists()


def test_reprocessed_dem_equals_the_live_one(replayed, request):
    """Against test_pel_scan.py's live run of the same model, seed and scale, if this session
    made one (``pytest tests/e2e``). The poses and every depth map are the same (the chain is
    deterministic given the same frames, and the simulated camera renders the same frames in
    both); the DEMs are the same to the bit when fusion took every depth map from its message,
    as live. When it was behind and read some from the depth files instead (a fast replay:
    fusion's periodic catch-up, ``from_files`` in pel_dem_inputs.json), the DEM differs
    (measured: 13 of 14 preview maps from files, final DEM 1.49 vs 1.44 mm after the plane,
    cells up to 11 mm apart): a file-versus-message difference inside fusion, reported to its
    owners; then only the accuracy is held to the live one's."""
    live = getattr(request.config, "_regolab_live_small", None)
    if live is None:
        pytest.skip(
            "no live small-scale run in this session (run tests/e2e/test_pel_scan.py with it)"
        )
    _, out, _, _, _ = replayed
    for name in ("preview", "refined"):
        assert json.loads((out / "poses" / f"{name}.json").read_text()) == json.loads(
            (live / "poses" / f"{name}.json").read_text()
        ), name
    for f in sorted((live / "depth").glob("*/*.npz")):
        a, b = np.load(f), np.load(out / f.relative_to(live))
        assert np.array_equal(a["depth"], b["depth"], equal_nan=True), f.name
    from_files = [
        p["from_files"]
        for d in (live, out)
        for p in json.loads((d / "dem" / "pel_dem_inputs.json").read_text())["passes"].values()
    ]
    truth = read_raster(live / "truth" / "height.tif")
    for stem in ("pel_dem", "pel_dem_preview"):
        a = read_raster(live / "dem" / f"{stem}.tif")
        b = read_raster(out / "dem" / f"{stem}.tif")
        assert a.data.shape == b.data.shape and np.array_equal(
            np.isnan(a.data), np.isnan(b.data)
        ), stem
        if not any(from_files):
            # measured: identical to the bit; 1 um allows a different summation order only
            assert np.nanmax(np.abs(a.data - b.data)) <= 1e-6, (
                stem,
                np.nanmax(np.abs(a.data - b.data)),
            )
    ma, mb = (
        dem_metrics(read_raster(live / "dem" / "pel_dem.tif"), truth),
        dem_metrics(read_raster(out / "dem" / "pel_dem.tif"), truth),
    )
    assert abs(ma["rmse_plane"] - mb["rmse_plane"]) <= 0.1 * ma["rmse_plane"], (ma, mb, from_files)


def test_player_keeps_the_records_order_across_topics(tmp_path):
    """A slow subscriber of two topics gets the record's messages in the record's order: the
    event recorded after four frames arrives after them, although the frames' queue alone would
    let it overtake them (rate 0: no timing holds it back). The subscriber starts after the
    player, which waits for it: nothing is lost."""
    rec_path = tmp_path / "two.mcap"
    rec = McapRecorder(rec_path)
    order = []
    gray = np.zeros((8, 8), np.uint8)
    for i in range(6):
        if i == 4:
            rec.add(
                "events",
                encode(
                    "pass_complete",
                    {"pass_id": "scan", "n_items": 4, "what": "done"},
                    seq=0,
                    source="motion",
                ),
            )
            order.append(("pass_complete", 0))
        rec.add(
            "frames",
            encode(
                "camera_frame",
                {
                    "frame_id": f"{i}/cam0",
                    "station": i,
                    "camera": "cam0",
                    "exposure_us": 1,
                    "gain": 1.0,
                    "x_axis": 0.1 * i,
                    "stamp_ns": i,
                },
                {"gray": gray, "R": np.eye(3), "C": np.zeros(3)},
                seq=i,
                source="camera",
            ),
        )
        order.append(("camera_frame", i))
    rec.close()
    log = tmp_path / "l.log"
    toml = tmp_path / "replay.toml"
    toml.write_text(f"""
[[node]]
name = "play"
module = "nodes.runtime.record"
params = {{mode = "play", path = "{rec_path}", rate = 0.0}}
outputs = {{f = "frames", e = "events"}}
[[node]]
name = "listener"
module = "rl_listener"
required = true
params = {{expect = 7, log = "{log}", work_s = 0.3}}
inputs = {{in = ["frames", "events"]}}
""")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        [str(ROOT), str(ROOT / "tests" / "runtime" / "fixtures"), env.get("PYTHONPATH", "")]
    )
    env.pop("REGOLAB_RUN_DIR", None)
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "nodes.runtime.cli",
            "launch",
            str(toml),
            "--run-dir",
            str(tmp_path / "run"),
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    got = [json.loads(line) for line in log.read_text().splitlines()]
    assert [(g["type"], g["seq"]) for g in got] == order, r.stdout
    assert [g["source"] for g in got] == ["camera"] * 4 + ["motion"] + ["camera"] * 2
    assert "play | INFO played 7 message(s)" in r.stdout
    # and the record is what was sent: the same bytes
    assert [decode(f).header.seq for _, _, f, _ in read_messages(rec_path)] == [s for _, s in order]


def test_a_record_without_the_scans_events_is_refused_at_once(replayed, tmp_path):
    """Orientation refines at the scan's ``done`` (motion/events): a record of the frames
    alone would leave the run waiting for ever, so the player refuses it before anything runs."""
    acq = replayed[0]
    frames_only = tmp_path / "frames_only.mcap"
    rec = McapRecorder(frames_only)
    for topic, _, frames, meta in read_messages(acq / "acquire.mcap"):
        if topic == "camera/frames":
            rec.add(topic, frames, meta["policy"])
    rec.close()
    t0 = time.monotonic()
    run = Run(
        "launch/reprocess.toml",
        tmp_path / "run",
        f"acq={acq}",
        f"record={frames_only}",
        f"out={tmp_path / 're'}",
        *SMALL,
    )
    try:
        rc = run.wait(120)
    finally:
        run.kill()
    assert rc != 0 and time.monotonic() - t0 < 60
    assert "has no topic(s) ['motion/events']" in "\n".join(run.lines), run.tail()
    assert run.alive() == []
