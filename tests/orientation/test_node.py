"""The orientation node as a process: preview poses per frame, refined poses on scan done."""

import json
import subprocess
from pathlib import Path

import numpy as np

from nodes.orientation.evaluate import pose_errors
from nodes.runtime import Publisher, Subscriber
from nodes.runtime.launch import node_argv, node_env

ROOT = Path(__file__).resolve().parents[2]


def orientation_argv(out, run, **params):
    """The orientation node on the files of a scan written to ``out``."""
    setup = out / "setup"
    return node_argv(
        "nodes.orientation",
        params={
            "calibration": str(setup / "calibration.json"),
            "out": str(out),
            "plan": str(setup / "plan.json"),
            **params,
        },
        inputs={"frames": "camera/frames", "events": "motion/events"},
        outputs={"poses": "orientation/poses"},
        run_dir=run,
    )


def test_node_publishes_preview_then_refined_poses_and_writes_files(small_scan, tmp_path):
    sc, frames, Rt, Ct, cams = small_scan(3)
    out = tmp_path / "out"
    sc.write_setup(out)
    run = tmp_path / "run"
    run.mkdir()
    proc = subprocess.Popen(
        orientation_argv(out, run),
        env=node_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        sub = Subscriber(run, "orientation/poses", "lossless")
        pub_f = Publisher(run, "camera/frames", "lossless", node="camera")
        pub_e = Publisher(run, "motion/events", "lossless", node="motion")
        assert pub_f.wait_for_subscribers(1, timeout=60)
        assert pub_e.wait_for_subscribers(1, timeout=60)
        xs = np.repeat(sc.plan.stations, len(cams))

        def send(k):
            f = frames[k]
            pub_f.send(
                "camera_frame",
                fields={
                    "frame_id": f.key,
                    "station": f.station,
                    "camera": f.camera,
                    "exposure_us": 8000.0,
                    "gain": 1.0,
                    "x_axis": float(xs[k]),
                    "stamp_ns": 0,
                },
                arrays={"gray": f.gray, "R": f.R, "C": f.C},
                frame_id=f.key,
            )

        def previews(n):
            got = []
            while len(got) < n:
                m = sub.recv(timeout=60)
                assert m is not None, "no preview pose"
                got.append(m)
            return got

        for k in range(len(frames) - 2):
            send(k)
        got = previews(len(frames) - 2)
        assert all(m.type == "camera_pose" and m.quality == "preview" for m in got)
        np.testing.assert_allclose(got[0].R, frames[0].R)
        assert got[0].covariance.shape == (6, 6) and np.all(
            np.linalg.eigvalsh(got[0].covariance) > 0
        )
        # "done" overtakes the last two frames: the adjustment must wait for them
        pub_e.send(
            "scan_event",
            fields={
                "event": "done",
                "station": len(sc.plan.stations) - 1,
                "n_stations": len(sc.plan.stations),
                "detail": "",
            },
        )
        send(len(frames) - 2)
        send(len(frames) - 1)
        got = previews(2)
        assert all(m.type == "camera_pose" and m.quality == "preview" for m in got)
        assert json.loads((out / "poses" / "preview.json").read_text()).keys() == {
            f.key for f in frames
        }
        m = sub.recv(timeout=60)
        assert m.type == "poses_complete" and m.quality == "preview"
        refined = {}
        while True:
            m = sub.recv(timeout=120)
            assert m is not None, "no refined poses"
            if m.type == "poses_complete":
                break
            assert m.quality == "refined"
            refined[m.frame_id] = m
        assert m.quality == "refined" and m.n_frames == len(frames)
        assert set(refined) == {f.key for f in frames}
        assert all(r.oriented and r.reprojection_rms_px < 0.1 for r in refined.values())
        doc = json.loads(Path(m.path).read_text())
        R = np.array([doc[f.key]["R"] for f in frames])
        C = np.array([doc[f.key]["C"] for f in frames])
        e = pose_errors(R, C, Rt, Ct)
        n = pose_errors([f.R for f in frames], [f.C for f in frames], Rt, Ct)
        assert e["centre_rms_mm_aligned"] < 0.5 * n["centre_rms_mm_aligned"]
    finally:
        proc.terminate()
        out_text, _ = proc.communicate(timeout=30)
    assert proc.returncode is not None, out_text


def test_frames_it_cannot_orient_are_listed_and_too_many_end_the_run(small_scan, tmp_path):
    """One frame of ten without texture cannot be oriented: listed as a failure; above a
    max_failed_fraction of 0.05 that ends the run (exit 1, the reason for the launcher)."""
    from nodes.runtime import watchdog

    sc, frames, _, _, cams = small_scan(3)
    out = tmp_path / "out"
    sc.write_setup(out)
    run = tmp_path / "run"
    run.mkdir()
    proc = subprocess.Popen(
        orientation_argv(out, run, max_failed_fraction=0.05),
        env=node_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    blank = frames[len(frames) // 2]
    try:
        pub_f = Publisher(run, "camera/frames", "lossless", node="camera")
        pub_e = Publisher(run, "motion/events", "lossless", node="motion")
        assert pub_f.wait_for_subscribers(1, timeout=60) and pub_e.wait_for_subscribers(
            1, timeout=60
        )
        for f in frames:
            gray = np.full_like(f.gray, 90) if f is blank else f.gray
            pub_f.send(
                "camera_frame",
                fields={
                    "frame_id": f.key,
                    "station": f.station,
                    "camera": f.camera,
                    "exposure_us": 8000.0,
                    "gain": 1.0,
                    "x_axis": 0.0,
                    "stamp_ns": 0,
                },
                arrays={"gray": gray, "R": f.R, "C": f.C},
                frame_id=f.key,
            )
        pub_e.send(
            "scan_event",
            fields={
                "event": "done",
                "station": len(sc.plan.stations) - 1,
                "n_stations": len(sc.plan.stations),
                "detail": "",
            },
        )
        text, _ = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, text
    fails = json.loads((out / "failures" / "orientation.json").read_text())["failures"]
    assert [(f["pass_id"], f["item"]) for f in fails] == [("refined", blank.key)], fails
    assert "not oriented" in fails[0]["reason"]
    why = watchdog.ended(run, "orientation", proc.pid)
    assert (
        why and f"orientation pass refined: 1 of {len(frames)} failed" in why and blank.key in why
    ), why
