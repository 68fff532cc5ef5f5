"""The scheduler and two matcher replicas as real processes sharing the pairs of a small scan;
one replica is killed with jobs in hand and every depth map still arrives."""

import json
import signal
import subprocess
import time
from pathlib import Path

import numpy as np

from nodes.lib.calibration import CameraModel, Rig, save_calibration
from nodes.runtime.launch import node_argv, node_env
from tests.stereo import synthetic as S

ROOT = Path(__file__).resolve().parents[2]
N_STATIONS = 5
STEP = 0.15


def calibration(path):
    # full resolution; .half() gives synthetic.K
    K = S.K.copy()
    K[0, 0] *= 2
    K[1, 1] *= 2
    K[0, 2] = (K[0, 2] + 0.5) * 2 - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * 2 - 0.5
    R, C = S.down_camera(0.0)
    save_calibration(Rig([CameraModel("cam0", 2 * S.W, 2 * S.H, K, np.zeros(5), R, C)]), path)


def start(module, name, run, params, inputs, outputs):
    argv = node_argv(
        module,
        name,
        params,
        inputs=dict(inputs),
        outputs=dict(outputs),
        policies={"stereo/pairs": "work"},
        run_dir=run,
    )
    return subprocess.Popen(argv, cwd=ROOT, env=node_env())


def start_rig(tmp_path, run, scheduler_params: dict) -> list[subprocess.Popen]:
    """The scheduler (its calibration written to ``tmp_path``, ``scheduler_params`` over it)
    and two matcher replicas, wired as in pel_scan.toml."""
    calibration(tmp_path / "calibration.json")
    procs = [
        start(
            "nodes.stereo.scheduler",
            "stereo_scheduler",
            run,
            {"calibration": str(tmp_path / "calibration.json"), **scheduler_params},
            [
                ("frames", "camera/frames"),
                ("poses", "orientation/poses"),
                ("depth", "stereo/depth"),
            ],
            [("pairs", "stereo/pairs"), ("passes", "stereo/depth")],
        )
    ]
    return procs + [
        start(
            "nodes.stereo",
            f"stereo_{i}",
            run,
            {"nominal_height": 0.0, "relief": 0.1},
            [("pairs", "stereo/pairs")],
            [("depth", "stereo/depth")],
        )
        for i in range(2)
    ]


def test_two_replicas_share_pairs_and_survive_a_kill(tmp_path):
    from nodes.runtime import Publisher, Subscriber

    run = tmp_path / "run"
    run.mkdir()
    procs = start_rig(tmp_path, run, {"timeout_s": 4.0})
    try:
        depth = Subscriber(run, "stereo/depth", node="test-depth")
        frames = Publisher(run, "camera/frames", node="test-camera")
        poses = Publisher(run, "orientation/poses", node="test-orientation")
        assert frames.wait_for_subscribers(1, timeout=60) and poses.wait_for_subscribers(
            1, timeout=60
        )
        tex = S.texture(7)
        for st in range(N_STATIONS):
            R, C = S.down_camera(STEP * st, tilt=(0.002 * st, -0.001, 0.003))
            fid = f"{st}/cam0"
            gray = S.render(tex, R, C)
            frames_shape = gray.shape
            frames.send(
                "camera_frame",
                {
                    "frame_id": fid,
                    "station": st,
                    "camera": "cam0",
                    "exposure_us": 1000.0,
                    "gain": 1.0,
                    "x_axis": STEP * st,
                    "stamp_ns": st,
                },
                {"gray": gray, "R": R, "C": C},
            )
            poses.send(
                "camera_pose",
                {
                    "frame_id": fid,
                    "station": st,
                    "camera": "cam0",
                    "quality": "preview",
                    "reprojection_rms_px": 0.0,
                    "n_points": 0,
                    "oriented": False,
                },
                {"R": R, "C": C, "covariance": np.eye(6)},
            )
        poses.send("poses_complete", {"quality": "preview", "n_frames": N_STATIONS, "path": ""})
        expected = {
            f"cam0/{a}-{b}" for a in range(N_STATIONS) for b in (a + 1, a + 2) if b < N_STATIONS
        }
        got, sources, complete, killed = [], set(), None, False
        deadline = time.monotonic() + 150
        # pass_complete and the depth maps come from different publishers, in no fixed order
        # (like fusion, wait for the announced number)
        while (complete is None or set(got) != expected) and time.monotonic() < deadline:
            m = depth.recv(timeout=0.5)
            if m is None:
                continue
            if m.type == "pass_complete":
                complete = m.fields
                continue
            got.append(m.fields["pair_id"])
            sources.add(m.header.source)
            assert "left" not in m.arrays  # a preview map goes without its frames
            err = np.abs(
                m.arrays["depth"]
                - S.plane_depth(
                    m.arrays["K"], m.arrays["R"], m.arrays["C"], m.arrays["depth"].shape[::-1]
                )
            )
            assert np.nanmedian(err) < 0.01, (m.fields["pair_id"], np.nanmedian(err))
            if not killed:
                # the other replica is busy with a pair by now: kill it with the job in hand
                victim = procs[2] if "stereo_0" in m.header.source else procs[1]
                victim.send_signal(signal.SIGKILL)
                victim.wait(timeout=10)
                killed = True
        assert complete == {"pass_id": "preview", "n_items": len(expected), "what": "depth_map"}
        # every pair; a pair twice when its first answer was later than the timeout (a slow
        # start on a loaded machine) or its replica died: fusion keeps the first one
        assert set(got) == expected
        # the refined pass, all at once, on the surviving replica
        for st in range(N_STATIONS):
            R, C = S.down_camera(STEP * st, tilt=(0.002 * st, -0.001, 0.003))
            poses.send(
                "camera_pose",
                {
                    "frame_id": f"{st}/cam0",
                    "station": st,
                    "camera": "cam0",
                    "quality": "refined",
                    "reprojection_rms_px": 0.1,
                    "n_points": 50,
                    "oriented": True,
                },
                {"R": R, "C": C, "covariance": np.eye(6) * 1e-8},
            )
        poses.send("poses_complete", {"quality": "refined", "n_frames": N_STATIONS, "path": ""})
        refined, complete = set(), None
        deadline = time.monotonic() + 120
        while (complete is None or refined != expected) and time.monotonic() < deadline:
            m = depth.recv(timeout=0.5)
            if m is not None and m.type == "pass_complete" and m.fields["pass_id"] == "refined":
                complete = m.fields
            elif m is not None and m.type == "depth_map" and m.fields["pass_id"] == "refined":
                refined.add(m.fields["pair_id"])
                # the final pass's maps carry the pair's frames as matched, for fusion
                a, b = m.fields["pair_id"].split("/")[1].split("-")
                assert m.fields["right_id"] == f"{b}/cam0"
                assert m.arrays["left"].shape == m.arrays["right"].shape == frames_shape
                Cb = S.down_camera(STEP * int(b), tilt=(0.002 * int(b), -0.001, 0.003))[1]
                assert np.allclose(m.arrays["C_right"], Cb)
        assert complete is not None and complete["n_items"] == len(expected) and refined == expected
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                raise
    assert procs[0].returncode == 0


def test_a_corrupted_frame_fails_its_pairs_once_and_the_pass_completes_without_them(tmp_path):
    """Station 2's image comes cut short: its 4 pairs of 7 cannot be matched. The scheduler
    refuses each once, naming the frame and its size, sends none to a replica, and announces
    the pass with the 3 others (its max_failed_fraction 0.6 allows 4 of 7); the failures are
    in failures/stereo.json."""
    from nodes.runtime import Publisher, Subscriber

    run = tmp_path / "run"
    run.mkdir()
    procs = start_rig(
        tmp_path,
        run,
        {"timeout_s": 60.0, "max_failed_fraction": 0.6, "out": str(tmp_path / "out")},
    )
    try:
        depth = Subscriber(run, "stereo/depth", node="test-depth")
        frames = Publisher(run, "camera/frames", node="test-camera")
        poses = Publisher(run, "orientation/poses", node="test-orientation")
        assert frames.wait_for_subscribers(1, timeout=60) and poses.wait_for_subscribers(
            1, timeout=60
        )
        tex = S.texture(7)
        for st in range(N_STATIONS):
            R, C = S.down_camera(STEP * st)
            gray = S.render(tex, R, C)
            if st == 2:
                gray = np.ascontiguousarray(gray[: gray.shape[0] // 2])
            fid = f"{st}/cam0"
            frames.send(
                "camera_frame",
                {
                    "frame_id": fid,
                    "station": st,
                    "camera": "cam0",
                    "exposure_us": 1000.0,
                    "gain": 1.0,
                    "x_axis": STEP * st,
                    "stamp_ns": st,
                },
                {"gray": gray, "R": R, "C": C},
            )
            poses.send(
                "camera_pose",
                {
                    "frame_id": fid,
                    "station": st,
                    "camera": "cam0",
                    "quality": "preview",
                    "reprojection_rms_px": 0.0,
                    "n_points": 0,
                    "oriented": False,
                },
                {"R": R, "C": C, "covariance": np.eye(6)},
            )
        poses.send("poses_complete", {"quality": "preview", "n_frames": N_STATIONS, "path": ""})
        bad = {"cam0/0-2", "cam0/1-2", "cam0/2-3", "cam0/2-4"}
        maps, answered, given_up, complete = set(), [], {}, None
        deadline = time.monotonic() + 150
        while complete is None and time.monotonic() < deadline:
            m = depth.recv(timeout=0.5)
            if m is None:
                continue
            if m.type == "pass_complete":
                complete = m.fields
            elif m.type == "depth_map":
                maps.add(m.fields["pair_id"])
            elif m.type == "work_failed" and not m.fields["final"]:
                answered.append(m.fields["item"])
                assert m.fields["retry"] is False and "one shape" in m.fields["reason"], m.fields
            elif m.type == "work_failed":
                given_up[m.fields["item"]] = m.fields
        assert complete == {"pass_id": "preview", "n_items": 3, "what": "depth_map"}
        assert maps == {"cam0/0-1", "cam0/3-4", "cam0/1-3"}
        assert answered == []  # no replica was given one
        assert set(given_up) == bad and all(f["attempts"] == 0 for f in given_up.values())
        assert all(
            "frame 2/cam0" in f["reason"] and "(120, 320)" in f["reason"] for f in given_up.values()
        ), given_up
        rec = json.loads((tmp_path / "out" / "failures" / "stereo.json").read_text())["failures"]
        assert {r["item"] for r in rec} == bad
        ann = json.loads(
            (tmp_path / "out" / "depth" / "preview" / "pass_complete.json").read_text()
        )
        assert set(ann["pair_ids"]) == maps
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                raise
    assert procs[0].returncode == 0
