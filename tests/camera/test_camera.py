"""Camera backends and the acquisition launch file."""

import logging
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from nodes.camera.__main__ import capture_station
from nodes.camera.backends import CameraError, FolderBackend, make_backend
from nodes.lib.debayer import bayer_to_gray_half
from nodes.runtime.launch import node_argv

ROOT = Path(__file__).resolve().parents[2]
log = logging.getLogger("test")


def test_folder_backend_replays_bayer_images(tmp_path):
    rng = np.random.default_rng(0)
    imgs = {}
    for st in (0, 1):
        for cam in ("cam0", "cam1"):
            imgs[st, cam] = rng.integers(0, 4096, (8, 12), dtype=np.uint16)
            cv2.imwrite(str(tmp_path / f"{st:03d}_{cam}.png"), imgs[st, cam])
    (tmp_path / "meta.json").write_text('{"1/cam1": {"exposure_us": 800, "gain": 2.0}}')
    b = FolderBackend(str(tmp_path))
    assert b.cameras == ["cam0", "cam1"]
    shots, err = capture_station(b, b.cameras, 1, [0.3, 0.3], 0, log)
    assert not err and [s[0] for s in shots] == ["cam0", "cam1"]
    np.testing.assert_array_equal(shots[1][1]["bayer"], imgs[1, "cam1"])
    assert shots[1][1]["exposure_us"] == 800 and shots[1][1]["gain"] == 2.0
    assert bayer_to_gray_half(shots[0][1]["bayer"]).shape == (4, 6)
    with pytest.raises(CameraError, match="station 5"):
        b.capture("cam0", 5, [0.0])


def test_folder_backend_names_a_missing_folder(tmp_path):
    with pytest.raises(CameraError, match="not found"):
        FolderBackend(str(tmp_path / "nope"))


def test_genicam_without_calibration_or_producer_file_fails_at_start_with_a_clear_message(tmp_path):
    base = node_argv("nodes.camera", params={"backend": "genicam"}, run_dir=tmp_path)
    p = subprocess.run(base, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "param 'calibration' is required" in p.stderr, p.stderr[-2000:]
    from sim.scenario import Scenario

    Scenario(3, 1, "small").write_setup(tmp_path)
    cal = ["-p", f"calibration={tmp_path / 'setup' / 'calibration.json'}"]
    p = subprocess.run(base + cal, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "camera cam0 has no serial" in p.stderr, p.stderr[-2000:]
    p = subprocess.run(
        base
        + cal
        + ["-p", 'serials={"cam0": "A", "cam1": "B"}', "-p", f"producer={tmp_path / 'vendor.cti'}"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 2 and "GenTL producer file not found" in p.stderr, p.stderr[-2000:]


def test_a_backend_named_by_the_launch_file_that_cannot_be_found_is_named():
    with pytest.raises(CameraError, match="sim.camera:NoSuchCamera"):
        make_backend({"backend": "sim.camera:NoSuchCamera"})
    with pytest.raises(CameraError, match="no_such_module"):
        make_backend({"backend": "no_such_module:Camera"})


def test_sim_timeouts_are_retried_then_reported():
    b = make_backend(
        {"backend": "sim.camera:SimCamera", "model": 3, "seed": 1, "scale": "small"}
        | {"inject_timeouts": 1}
    )
    shots, err = capture_station(b, ["cam0"], 0, [b.scenario.plan.stations[0]] * 2, 1, log)
    assert not err and shots[0][1]["bayer"].shape == (480, 640)
    b._timeouts_left = 3
    shots, err = capture_station(b, ["cam0"], 0, [0.3, 0.3], 1, log)
    assert "timed out 2 times" in err


def test_acquire_launch_records_every_frame_once(tmp_path):
    """The whole simulated acquisition; a recorder started by hand gets the same frames."""
    from messages import decode
    from nodes.lib.canbus import wait_tcp
    from nodes.lib.scan_plan import load_plan
    from nodes.runtime.record import read_messages
    from tests.motion.mo_helpers import env, free_port

    out, run = tmp_path / "out", tmp_path / "run"
    port = free_port()
    launch = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "nodes.runtime.cli",
            "launch",
            str(ROOT / "launch" / "acquire.toml"),
            "--run-dir",
            str(run),
            f"out={out}",
            f"can_port={port}",
        ],
        cwd=ROOT,
        env=env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    wait_tcp(port, timeout=60)
    hand = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "nodes.runtime.cli",
            "--run-dir",
            str(run),
            "record",
            "-o",
            str(tmp_path / "hand.mcap"),
            "camera/frames",
            "--name",
            "hand_record",
        ],
        cwd=ROOT,
        env=env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        try:
            text, _ = launch.communicate(timeout=240)
        except subprocess.TimeoutExpired:
            launch.kill()
            raise AssertionError(
                "acquire.toml did not end within 240 s:\n" + launch.communicate()[0][-3000:]
            ) from None
    finally:
        if launch.poll() is None:
            launch.kill()
        time.sleep(1.0)
        hand.send_signal(2)
        hand_text, _ = hand.communicate(timeout=30)
    assert launch.returncode == 0, text[-3000:]
    plan = load_plan(out / "setup" / "plan.json")
    frames = []
    for topic, _, fr, _ in read_messages(out / "acquire.mcap"):
        if topic == "camera/frames":
            frames.append(decode(fr))
    ids = [m.fields["frame_id"] for m in frames]
    n_cams = len({m.fields["camera"] for m in frames})
    assert n_cams == 2 and len(ids) == len(set(ids)) == plan.n_stations * n_cams
    for m in frames:
        st = m.fields["station"]
        assert m.fields["x_axis"] == pytest.approx(plan.stations[st], abs=2e-5)
        assert m.arrays["gray"].shape == (240, 320) and m.arrays["bayer"].shape == (480, 640)
        assert m.arrays["C"][0] > m.fields["x_axis"] - 1.0
    hand_ids = [
        decode(fr).fields["frame_id"]
        for t, _, fr, _ in read_messages(tmp_path / "hand.mcap")
        if t == "camera/frames"
    ]
    assert sorted(hand_ids) == sorted(ids), hand_text[-2000:]
