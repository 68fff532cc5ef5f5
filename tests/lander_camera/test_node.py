"""The lander camera node as a real process: hardware-in-the-loop service and descent run."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from nodes.lander_camera.camera import PinholeCamera, look_at
from nodes.lander_camera.hil import HilClient, RequestError, parse_request
from nodes.lander_camera.render import Renderer
from nodes.lander_camera.scene import load_scene
from nodes.lander_camera.testset import make_tileset
from nodes.lander_camera.trajectory import descent
from nodes.runtime import Subscriber
from nodes.runtime.launch import node_argv, node_env

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def tiles(tmp_path_factory):
    d = tmp_path_factory.mktemp("tiles")
    return make_tileset(
        d,
        base="synthetic",
        site_size_m=60.0,
        base10_size_m=1000.0,
        synthetic_size_m=24000.0,
        seed=3,
    )


def start_lander_camera(run, params: dict, **wiring) -> subprocess.Popen:
    """The node as a process of run dir ``run``, its tiles input on fusion/tiles (``wiring``:
    more of ``node_argv``'s outputs, policies), its output a text pipe."""
    return subprocess.Popen(
        node_argv(
            "nodes.lander_camera",
            params=params,
            inputs={"tiles": "fusion/tiles"},
            run_dir=run,
            **wiring,
        ),
        env=node_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def test_bad_requests_are_refused():
    R = np.eye(3)
    with pytest.raises(RequestError, match="t"):
        parse_request({"R": R.tolist(), "C": [0, 0, 1]})
    with pytest.raises(RequestError, match="rotation"):
        parse_request({"t": 0.0, "R": (2 * R).tolist(), "C": [0, 0, 1]})
    with pytest.raises(RequestError):
        parse_request({"t": 0.0, "R": [[1, 0], [0, 1]], "C": [0, 0, 1]})


@pytest.mark.parametrize(
    "params",
    [{"mode": "descent", "out_dir": "frames", "realtime_priority": 10}, {"realtime_priority": 100}],
    ids=["in a descent", "out of range"],
)
def test_a_realtime_priority_it_cannot_take_stops_the_node_naming_it(tiles, tmp_path, params):
    """A descent renders without pause (at SCHED_FIFO it would starve the run), and SCHED_FIFO
    has priorities 1-99: either stops the node at its start with the parameter's name."""
    params = {"mode": "hil", "index": str(tiles), "exit_when_done": False, **params}
    p = start_lander_camera(tmp_path / "run", params)
    out, _ = p.communicate(timeout=120)
    assert p.returncode == 2, out
    assert "param realtime_priority" in out and "mode hil only" in out, out


def test_hil_serves_the_image_of_exactly_that_pose(tiles, tmp_path):
    """The node waits for fusion's tiles_ready (as in the whole system), then answers each
    pose request with the frame of exactly that pose and time, and publishes it."""
    from nodes.runtime import Publisher, ServiceError

    params = {
        "mode": "hil",
        "width": 80,
        "height": 64,
        "fov_deg": 45.0,
        "sun_el_deg": 12.0,
        "exit_when_done": False,
    }
    run = tmp_path / "run"
    pub = Publisher(run, "fusion/tiles", "lossless", node="fusion")
    p = start_lander_camera(
        run, params, outputs={"images": "lander/images"}, policies={"lander/images": "latest"}
    )
    try:
        sub = Subscriber(run, "lander/images", "latest")
        client = HilClient(run)
        scene = load_scene(tiles, 135.0, 12.0)
        local = Renderer(scene, PinholeCamera.from_fov(80, 64, 45.0))
        site = np.array([scene.site["x"], scene.site["y"], 0.0])
        site[2] = float(scene.height(site[0], site[1]))
        with pytest.raises(ServiceError, match="no tile set"):
            client.request(0.0, np.eye(3), site + [0, 0, 100.0], timeout=60.0)
        assert pub.wait_for_subscribers(1, timeout=30.0)
        pub.send("tiles_ready", {"index_path": str(tiles), "n_tiles": 3})
        for t, C in [(3.25, site + [200.0, -300.0, 1500.0]), (7.5, site + [5.0, 2.0, 40.0])]:
            R = look_at(C, site)
            rep = None
            while rep is None:  # until the tiles are loaded
                try:
                    rep = client.request(t, R, C, timeout=120.0)
                except ServiceError as e:
                    assert "no tile set" in str(e)
                    time.sleep(0.2)
            want = local.render(R, C, t)
            assert rep["t"] == t
            assert rep["image"].shape == (64, 80) and rep["image"].dtype == np.uint16
            assert np.array_equal(rep["image"], want.image)
            assert np.allclose(rep["range"], want.range, equal_nan=True)
            assert np.allclose(rep["C"], C) and abs(rep["altitude_m"] - want.altitude_m) < 1e-6
            # the same pose in the Moon's body-fixed frame: the same image, the pose answered
            # in that frame
            Rb, Cb = scene.site_frame.pose_to("moon_body_fixed", R, C)
            repb = client.request(t, Rb, Cb, timeout=60.0, frame="moon_body_fixed")
            assert repb["frame"] == "moon_body_fixed" and rep["frame"] == "site_enu"
            assert np.array_equal(repb["image"], want.image)
            assert np.allclose(repb["C"], Cb, atol=1e-6) and np.allclose(repb["R"], Rb, atol=1e-12)
        slim = client.request(
            3.25, look_at(site + [0, 0, 500.0], site), site + [0, 0, 500.0], with_range=False
        )
        assert "range" not in slim and slim["image"].shape == (64, 80)
        with pytest.raises(Exception, match="rotation"):
            client.request(1.0, 2 * np.eye(3), site + [0, 0, 100.0])
        sub.refresh()  # the node's publisher is registered by now
        time.sleep(0.5)  # connecting is asynchronous
        Rb, Cb = scene.site_frame.pose_to(
            "moon_body_fixed", look_at(site + [0, 0, 300.0], site), site + [0, 0, 300.0]
        )
        client.request(9.0, Rb, Cb, frame="moon_body_fixed")
        msg = None
        deadline = time.monotonic() + 30
        while msg is None and time.monotonic() < deadline:
            msg = sub.recv(timeout=1.0)
            if msg is not None and msg.fields["t"] != 9.0:
                msg = None  # an older frame: the latest one is coming
        assert msg is not None and msg.type == "lander_image"
        assert msg.arrays["image"].shape == (64, 80)
        assert msg.header.frame_id == "moon_body_fixed" and np.allclose(
            msg.arrays["C"], Cb, atol=1e-6
        )
        client.close()
        sub.close()
    finally:
        pub.close(0)
        p.send_signal(signal.SIGINT)
        out, _ = p.communicate(timeout=30)
    assert p.returncode == 0, out


def test_descent_launch_writes_frames_and_poses(tiles, tmp_path):
    out = tmp_path / "out"
    toml = (
        (ROOT / "launch" / "descent.toml")
        .read_text()
        .replace(
            "exit_when_done = true",
            "exit_when_done = true\nwidth = 96\nheight = 96\n"
            'truth_layers = ["slope_deg", "shadow", "site"]',
        )
    )
    f = tmp_path / "descent.toml"
    f.write_text(toml)
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "nodes.runtime.cli",
            "launch",
            str(f),
            f"index={tiles}",
            f"out={out}",
            "n_frames=4",
            "sun_el_deg=10.0",
            "frame=moon_body_fixed",
            "--run-dir",
            str(tmp_path / "run"),
        ],
        env=node_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert p.returncode == 0, p.stdout + p.stderr
    frames = sorted((out / "descent").glob("*.png"))
    assert [x.name for x in frames] == [f"{k:05d}.png" for k in range(4)]
    img = cv2.imread(str(frames[-1]), cv2.IMREAD_UNCHANGED)
    assert img.dtype == np.uint16 and img.shape == (96, 96) and img.max() > 0
    rec = json.loads((out / "descent" / "poses.json").read_text())
    assert len(rec["frames"]) == 4
    scene = load_scene(tiles, 135.0, 10.0)
    site = np.array([scene.site["x"], scene.site["y"], 0.0])
    site[2] = float(scene.height(site[0], site[1]))
    want = descent(site, 4)
    assert rec["pose_frame"] == "moon_body_fixed"
    for r, w in zip(rec["frames"], want, strict=True):  # body-fixed poses, back in the scene
        Rs, Cs = scene.site_frame.pose_from("moon_body_fixed", r["R"], r["C"])
        assert (
            np.allclose(Cs, w.C, atol=1e-6) and np.allclose(Rs, w.R, atol=1e-12) and r["t"] == w.t
        )
    assert rec["frames"][0]["altitude_m"] > 15000 and rec["frames"][-1]["altitude_m"] < 3
    rng = cv2.imread(str(out / "descent" / rec["frames"][-1]["range"]), cv2.IMREAD_UNCHANGED)
    assert rng.dtype == np.float32 and 0.0 < np.nanmin(rng) < 2.5  # 2 m above the site
    # truth layers per frame: the last frame, 2 m above the site, sees only the site's DEM
    with np.load(out / "descent" / rec["frames"][-1]["truth"]) as z:
        assert sorted(z.files) == ["shadow", "site", "slope_deg"]
        assert z["site"].shape == (96, 96) and z["site"].all()
        assert np.nanmax(z["slope_deg"]) < 80 and set(np.unique(z["shadow"])) <= {0, 1}
    lines = (out / "descent" / "poses.csv").read_text().splitlines()
    assert len(lines) == 5 and lines[0].startswith("frame,t,x,y,z,qw")
    assert lines[1].endswith(",moon_body_fixed")


def test_a_respawned_descent_catches_up_from_the_run_folders_tiles(tiles, tmp_path):
    """A lander camera (re)started after fusion's tiles_ready went out, with no publisher
    left to hear from: it renders the descent from ``catch_up_index``, but only from a tile
    index written during this run (one older than the launch is an earlier run's)."""
    import os

    from nodes.runtime import registry

    run = tmp_path / "run"
    launched = time.time()
    registry.write_json(run / "launch.json", {"time": launched})
    os.utime(tiles, (launched - 600, launched - 600))  # an earlier run's
    p = start_lander_camera(
        run,
        {
            "mode": "descent",
            "catch_up_index": str(tiles),
            "out_dir": str(tmp_path / "descent"),
            "n_frames": 3,
            "width": 64,
            "height": 64,
            "exit_when_done": True,
        },
    )
    try:
        deadline = time.monotonic() + 60
        while not (run / "nodes" / "lander_camera.json").is_file():  # up
            assert p.poll() is None and time.monotonic() < deadline
            time.sleep(0.1)
        time.sleep(3 * 2.0)  # three looks at the stale index
        assert p.poll() is None and not (tmp_path / "descent").exists()
        os.utime(tiles)  # now this run's
        out, _ = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, out
    assert "caught up" in out
    assert len(list((tmp_path / "descent").glob("0*.png"))) == 3, out
