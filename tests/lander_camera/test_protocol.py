"""The open HIL protocol (nodes/lander_camera/PROTOCOL.md) against a real node of hil.toml:
a C client built from the page alone, bad requests refused, per-request sun and camera."""

from __future__ import annotations

import shutil
import signal
import subprocess
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zmq

from nodes.lander_camera.camera import PinholeCamera, look_at
from nodes.lander_camera.hil import HilClient
from nodes.lander_camera.photometry import Sensor
from nodes.lander_camera.render import Renderer
from nodes.lander_camera.scene import load_scene, relight
from nodes.lander_camera.testset import make_tileset
from nodes.runtime import ServiceError

from ..e2e.runs import Run, free_port
from ..runtime.rt_helpers import may_realtime
from .readme_example import run_hil_example

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
NADIR = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]
SUN_EL = 12.0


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


@pytest.fixture(scope="module")
def server(tiles, tmp_path_factory):
    """launch/hil.toml on a free loopback port: (endpoint, Run)."""
    port = free_port()
    endpoint = f"tcp://127.0.0.1:{port}"
    run = Run(
        "launch/hil.toml",
        tmp_path_factory.mktemp("run"),
        f"index={tiles}",
        f"hil_endpoint={endpoint}",
        "width=80",
        "height=64",
        f"sun_el_deg={SUN_EL}",
    )
    try:
        run.wait_for("HIL protocol (PROTOCOL.md) on " + endpoint, 300)
        yield endpoint, run
    finally:
        run.signal(signal.SIGINT)
        rc = run.wait(60)
        assert rc == 130 and "Traceback" not in run.tail(), run.tail()  # 130: stopped by Ctrl-C
        assert not run.alive()


@pytest.fixture(scope="module")
def client(server):
    c = HilClient(server[0])
    yield c
    c.close()


@pytest.fixture(scope="module")
def scene(tiles):
    return load_scene(tiles, 135.0, SUN_EL)


def ground(scene):
    x, y = scene.site["x"], scene.site["y"]
    return np.array([x, y, float(scene.height(x, y))])


def read_pgm16(path: Path) -> np.ndarray:
    data = path.read_bytes()
    head = data.split(b"\n", 3)
    assert head[0] == b"P5" and head[2] == b"65535", head[:3]
    w, h = map(int, head[1].split())
    return np.frombuffer(head[3], ">u2").reshape(h, w).astype(np.uint16)


def test_c_client_renders_a_frame_from_the_page_alone(server, scene, tmp_path):
    """A C program (libzmq + msgpack-c, no Python, no run folder, run in an empty folder
    with an empty environment) gets the frame of exactly its pose: the one a local renderer
    makes for the same pose, bit for bit; and its bad requests are refused."""
    pc = shutil.which("pkg-config")
    assert pc and shutil.which("gcc"), "gcc and pkg-config are needed (make setup installs them)"
    flags = subprocess.run(
        [pc, "--cflags", "--libs", "libzmq", "msgpack"], capture_output=True, text=True
    )
    assert flags.returncode == 0, (
        "libzmq3-dev and libmsgpack-dev are needed (make setup): " + flags.stderr
    )
    exe = tmp_path / "hil_client"
    cc = subprocess.run(
        [
            "gcc",
            "-O1",
            "-Wall",
            "-Werror",
            "-o",
            str(exe),
            str(HERE / "hil_client.c"),
            *flags.stdout.split(),
            "-lm",
        ],
        capture_output=True,
        text=True,
    )
    assert cc.returncode == 0, cc.stderr
    work = tmp_path / "empty"
    work.mkdir()
    p = subprocess.run(
        [str(exe), server[0], "frame.pgm", "30"],
        cwd=work,
        env={},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert p.returncode == 0, p.stdout + p.stderr
    assert "centre_range=" in p.stdout and p.stdout.count("refused:") == 2
    img = read_pgm16(work / "frame.pgm")
    C = ground(scene) + [0.0, 0.0, 30.0]
    want = Renderer(scene, PinholeCamera.from_fov(65, 49, 40.0)).render(np.array(NADIR), C, 2.5)
    assert img.shape == (49, 65)
    assert np.array_equal(img, want.image)


@pytest.mark.parametrize(
    "body, words",
    [
        ({"t": 0.0, "R": NADIR, "C": "below"}, "below the terrain"),
        ({"t": 0.0, "R": NADIR, "C": "inside"}, "below the terrain"),  # on the surface itself
        ({"t": 0.0, "R": NADIR, "C": [1e6, 0.0, 100.0]}, "outside the tiles"),
        ({"t": 0.0, "R": [[1, 0, 0], [0, 1, 0], [0, 0, 2]], "C": "above"}, "not a rotation"),
        (
            {"t": 0.0, "R": [[1, 0, 0], [0, 1, 0], [0, 0, -1]], "C": "above"},
            "not a rotation",
        ),  # a mirror
        ({"t": 0.0, "q": [1.0, 0.0, 0.0, 0.2], "C": "above"}, "unit quaternion"),
        ({"t": 0.0, "R": NADIR, "q": [0, 1, 0, 0], "C": "above"}, "exactly one of R"),
        ({"t": 0.0, "R": NADIR, "C": "above", "frame": "ecef"}, "frame must be one of"),
        ({"t": 0.0, "R": NADIR, "C": "above", "zoom": 2}, "unknown field 'zoom'"),
        (
            {"t": 0.0, "R": NADIR, "C": "above", "camera": {"iso": 100}},
            "unknown field 'iso' in camera",
        ),
        ({"t": 0.0, "R": NADIR, "C": "above", "camera": {"bit_depth": 20}}, "bit_depth"),
        (
            {"t": 0.0, "R": NADIR, "C": "above", "sun": {"az_deg": 10.0, "el_deg": -2.0}},
            "sun elevation",
        ),
        (
            {"t": 0.0, "R": NADIR, "C": "above", "layers": ["albedo"]},
            "unknown truth layer 'albedo'",
        ),
        ({"R": NADIR, "C": "above"}, "needs t"),
        ({"t": 0.0, "R": NADIR, "C": "above", "op": "fly"}, "op must be one of"),
        ({"t": 0.0, "R": NADIR, "C": "above", "protocol": 2}, "protocol 2"),
    ],
)
def test_bad_requests_get_an_error_never_a_picture(server, scene, body, words):
    g = ground(scene)
    at = {"below": g - [0, 0, 2408.0], "inside": g, "above": g + [0, 0, 100.0]}
    if isinstance(body.get("C"), str):
        body = {**body, "C": at[body["C"]].tolist()}
    sock = zmq.Context.instance().socket(zmq.REQ)
    sock.linger = 0
    sock.connect(server[0])
    try:
        sock.send(msgpack.packb({**body, "request_id": 41}))
        assert sock.poll(120_000)
        rep = msgpack.unpackb(sock.recv(), raw=False)
    finally:
        sock.close()
    assert rep["ok"] is False and "image" not in rep and rep["request_id"] == 41
    assert words in rep["error"], rep["error"]


def test_not_msgpack_and_dealer_clients(server, scene):
    """Bytes that are no msgpack map get an error; a DEALER with two requests in flight gets
    both replies, in order."""
    ctx = zmq.Context.instance()
    sock = ctx.socket(zmq.DEALER)
    sock.linger = 0
    sock.connect(server[0])
    try:
        sock.send_multipart([b"", b"\xc1 not msgpack"])
        assert sock.poll(120_000)
        rep = msgpack.unpackb(sock.recv_multipart()[-1], raw=False)
        assert rep["ok"] is False and "not a msgpack map" in rep["error"]
        C = (ground(scene) + [0, 0, 200.0]).tolist()
        for k in (1, 2):
            sock.send_multipart(
                [
                    b"",
                    msgpack.packb(
                        {
                            "t": float(k),
                            "request_id": k,
                            "q": [0, 1, 0, 0],
                            "C": C,
                            "with_range": False,
                        }
                    ),
                ]
            )
        got = []
        for _ in range(2):
            assert sock.poll(120_000)
            frames = sock.recv_multipart()
            assert frames[0] == b""
            got.append(msgpack.unpackb(frames[-1], raw=False))
        assert [r["request_id"] for r in got] == [1, 2] and all(r["ok"] for r in got)
        assert "range" not in got[0] and got[0]["t"] == 1.0
    finally:
        sock.close()


def test_per_request_sun_camera_and_exposure(client, scene):
    """A request's sun and camera give the frame a renderer made for that sun and camera;
    the next request without them is the node's again."""
    C = ground(scene) + [40.0, -30.0, 120.0]
    R = look_at(C, ground(scene))
    base = client.request(3.0, R, C)
    cam = {
        "width": 40,
        "height": 30,
        "fov_deg": 35.0,
        "dist": [-0.05, 0.01, 0.0, 0.0, 0.0],
        "psf_sigma_px": 0.8,
        "bit_depth": 12,
        "read_noise_e": 20.0,
        "full_well_e": 12000.0,
    }
    rep = client.request(
        3.0, R, C, sun={"az_deg": 250.0, "el_deg": 35.0}, camera=cam, exposure_s=0.002
    )
    lit = relight(scene, 250.0, 35.0)
    sensor = Sensor(full_well_e=12000.0, read_noise_e=20.0, bit_depth=12, psf_sigma_px=0.8)
    want = Renderer(lit, PinholeCamera.from_fov(40, 30, 35.0, cam["dist"]), sensor=sensor).render(
        R, C, 3.0, exposure_s=0.002
    )
    assert rep["image"].shape == (30, 40) and np.array_equal(rep["image"], want.image)
    assert rep["image"].max() <= 4095 and rep["camera"]["max_dn"] == 4095
    assert abs(rep["exposure_s"] - 0.002) < 1e-12
    assert abs(rep["sun"]["az_deg"] - 250.0) < 1e-9 and abs(rep["sun"]["el_deg"] - 35.0) < 1e-9
    # the sun as a vector in the body-fixed frame: the same sun
    d = scene.site_frame.axes @ np.asarray(rep["sun"]["dir"])
    Rb, Cb = scene.site_frame.pose_to("moon_body_fixed", R, C)
    repb = client.request(
        3.0,
        Rb,
        Cb,
        frame="moon_body_fixed",
        sun={"dir": (5.0 * d).tolist()},
        camera=cam,
        exposure_s=0.002,
    )
    assert np.array_equal(repb["image"], want.image)
    again = client.request(3.0, R, C)
    assert np.array_equal(again["image"], base["image"]) and again["image"].shape == (64, 80)
    assert not np.array_equal(base["image"][:30, :40], rep["image"])


def test_info_places_a_camera_and_the_service_speaks_the_same(server, client, scene):
    """info gives the ground under the site (the README's example builds its pose from it);
    the service of the run folder answers the same request with the same frame."""
    info = client.info()
    assert np.allclose(info["site"]["site_enu"], ground(scene), atol=1e-3)
    assert info["frame"] == "site_enu" and info["camera"]["width"] == 80
    infob = client.info(frame="moon_body_fixed")
    assert np.allclose(infob["site"]["C"], scene.site_frame.to_body_fixed(ground(scene)), atol=1e-3)
    C = np.asarray(info["site"]["site_enu"]) + [0, 0, 500.0]
    a = client.request(12.5, look_at(C, info["site"]["site_enu"]), C)
    svc = HilClient(server[1].run_dir)
    try:
        b = svc.request(12.5, look_at(C, info["site"]["site_enu"]), C)
        assert np.array_equal(a["image"], b["image"]) and abs(a["altitude_m"] - 500.0) < 1e-3
        with pytest.raises(ServiceError, match="below the terrain"):
            svc.request(12.5, np.array(NADIR), C - [0, 0, 1000.0])
    finally:
        svc.close()


# Samples the scheduling class of every thread of process argv[1] until a line comes on
# its standard input, from SCHED_FIFO argv[2] where permitted: a process of its own, so that
# no thread holding this test's GIL (and kept off the cores by the render) can stall it.
WATCH = """
import json, os, select, sys

pid, priority = int(sys.argv[1]), int(sys.argv[2])
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
except PermissionError:
    pass
samples = []
print("watching", flush=True)
while not select.select([sys.stdin], [], [], 0.0005)[0]:
    seen = []
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            t = int(tid)
            seen.append((os.sched_getscheduler(t), os.sched_getparam(t).sched_priority))
        except ProcessLookupError:
            pass  # a thread that ended meanwhile
    samples.append(seen)
print(json.dumps(samples))
"""


def test_each_render_runs_on_the_real_time_scheduler_and_the_rest_at_the_nice(server, client):
    """hil.toml's ``realtime``: while a frame renders (after the first), every thread of the
    node is on SCHED_FIFO at that priority, and back on the normal scheduler when the reply
    comes (where a process may take that class; without the right, the log says it renders
    at its nice and no thread is ever SCHED_FIFO). Watched by a process at a higher
    real-time priority, which the render cannot keep from its core."""
    import json
    import os
    import sys
    import tomllib

    endpoint, run = server
    priority = tomllib.loads((ROOT / "launch" / "hil.toml").read_text())["args"]["realtime"]
    info = client.info()
    ground_enu = info["site"]["site_enu"]
    C = np.asarray(ground_enu) + [0, 0, 200.0]
    client.request(1.0, look_at(C, ground_enu), C)  # the first frame: at the nice
    pid = run.node_pid("lander_camera")
    watch = subprocess.Popen(
        [sys.executable, "-c", WATCH, str(pid), str(min(priority + 10, 99))],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert watch.stdout.readline().strip() == "watching"
        # a large frame: tens of ms of rendering to watch
        client.request(2.0, look_at(C, ground_enu), C, camera={"width": 1024, "height": 1024})
    finally:
        out, _ = watch.communicate("stop\n", timeout=60)
    samples = [[tuple(c) for c in s] for s in json.loads(out)]
    after = samples[-1]
    fifo = (os.SCHED_FIFO, priority)
    if may_realtime():
        run.wait_for(f"rendering on SCHED_FIFO at priority {priority}", 30)
        assert any(len(s) > 2 and set(s) == {fifo} for s in samples), samples[::50]
        assert {c for c, _ in after} == {os.SCHED_OTHER}, after
    else:
        run.wait_for("param realtime_priority: SCHED_FIFO", 30)
        assert all(c != os.SCHED_FIFO for s in samples for c, _ in s)


def test_off_loopback_the_protocol_is_curve_only(tiles, tmp_path):
    """hil_endpoint on all interfaces: without keys the launch refuses to start, with keys
    a client with an authorised key pair gets frames and a plain client gets nothing."""
    from nodes.runtime.keys import make_keys

    port = free_port()
    run = Run(
        "launch/hil.toml",
        tmp_path / "run0",
        f"index={tiles}",
        f"hil_endpoint=tcp://0.0.0.0:{port}",
        "width=32",
        "height=32",
    )
    rc = run.wait(120)
    assert rc != 0 and "refusing to bind tcp://0.0.0.0" in run.tail(), run.tail()
    keys = tmp_path / "keys"
    make_keys(keys)
    run = Run(
        "launch/hil.toml",
        tmp_path / "run1",
        f"index={tiles}",
        f"hil_endpoint=tcp://0.0.0.0:{port}",
        "width=32",
        "height=32",
        f"keys={keys}",
    )
    try:
        run.wait_for("HIL protocol (PROTOCOL.md) on", 300)
        cli = HilClient(f"tcp://127.0.0.1:{port}", keys=str(keys))
        try:
            info = cli.info(timeout=60)
            C = np.asarray(info["site"]["site_enu"]) + [0, 0, 100.0]
            rep = cli.request(0.5, NADIR, C, timeout=60)
            assert rep["image"].shape == (32, 32) and rep["image"].max() > 0
        finally:
            cli.close()
        plain = zmq.Context.instance().socket(zmq.REQ)
        plain.linger = 0
        plain.connect(f"tcp://127.0.0.1:{port}")
        try:
            plain.send(msgpack.packb({"op": "info"}))
            assert not plain.poll(3000)  # no CURVE handshake: no answer at all
        finally:
            plain.close()
    finally:
        run.signal(signal.SIGINT)
        assert run.wait(60) == 130, run.tail()


def test_the_readme_example_runs_as_written(server):
    """The README's HIL client block, against hil.toml (only the port is this test's)."""
    ns = run_hil_example(server[0])
    rep, rep_b, rep_c = ns["rep"], ns["rep_b"], ns["rep_c"]
    assert 1400.0 < rep["altitude_m"] < 1600.0 and rep["image"].shape == (
        64,
        80,
    )  # above the ground under C
    assert np.array_equal(rep["image"], rep_b["image"]) and rep_b["frame"] == "moon_body_fixed"
    assert (rep["image"] > 0).mean() > 0.5 and np.isfinite(rep["range"]).mean() > 0.99
    assert (
        rep["layers"]["slope_deg"].shape == (64, 80) and rep["layers"]["shadow"].dtype == np.uint8
    )
    assert rep_c["image"].shape == (512, 512) and rep_c["image"].max() <= 4095
