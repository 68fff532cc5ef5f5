"""regolab nodes/topics/echo/hz/call against a running launch; MCAP record and replay."""

import json
import signal
import subprocess
import time

import numpy as np
from rt_helpers import PY, env, launch, node, read_log, wait_for

from messages import decode
from nodes.runtime import Publisher, registry
from nodes.runtime.record import read_messages


def regolab(*args, timeout=60):
    r = subprocess.run(
        [PY, "-m", "nodes.runtime.cli", *args],
        env=env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    return r.returncode, r.stdout + r.stderr


SYSTEM = """
[topics]
chat = "lossless"
live = "latest"
[[node]]
name = "listener"
module = "rl_listener"
inputs = {in = "chat"}
[[node]]
name = "talker"
module = "rl_talker"
params = {count = 100000, period = 0.05}
outputs = {out = "chat"}
[[node]]
name = "viewer_feed"
module = "rl_talker"
params = {count = 100000, period = 0.1, size = 1024}
outputs = {out = "live"}
"""


def test_introspection_of_a_running_system(tmp_path):
    p = launch(SYSTEM, tmp_path, wait=False)
    rd = str(tmp_path / "run")
    try:
        assert wait_for(
            lambda: (
                len(registry.nodes(tmp_path / "run")) == 3
                and all(n["state"] == "ready" for n in registry.nodes(tmp_path / "run"))
            ),
            60,
        )
        assert (tmp_path / "run").absolute() in registry.live_runs()  # found from any shell
        rc, out = regolab("--run-dir", rd, "nodes")
        assert rc == 0 and all(n in out for n in ("listener", "talker", "viewer_feed")), out
        assert out.count("ready") == 3

        def chat_row():  # once a heartbeat has brought the rates
            out = regolab("--run-dir", rd, "topics")[1]
            row = next((r for r in out.splitlines() if r.startswith("chat ")), "")
            return (row, out) if len(row.split()) > 3 and float(row.split()[3]) > 0 else None

        got = wait_for(chat_row, 20, 0.5)
        assert got, regolab("--run-dir", rd, "topics")[1]
        line, out = got
        assert "lossless" in line and "pass_complete" in line and "talker -> listener" in line, out
        rate = float(line.split()[3])
        assert 5 < rate < 25, line  # ~20 Hz
        assert "latest" in next(row for row in out.splitlines() if row.startswith("live "))
        rc, out = regolab("--run-dir", rd, "echo", "live", "-n", "2", "--timeout", "20")
        assert (
            rc == 0 and out.count('"type": "camera_frame"') == 2 and "gray: uint8[32, 32]" in out
        ), out
        rc, out = regolab("--run-dir", rd, "hz", "chat", "-n", "3", "--window", "2")
        last = out.strip().splitlines()[-1]
        assert 10 < float(last.split()[1]) < 25, out
        rc, out = regolab("--run-dir", rd, "call", "echo", '{"x": 1}')
        assert rc == 0 and json.loads(out) == {"echo": {"x": 1}, "node": "listener"}, out
        rc, out = regolab("--run-dir", rd, "call", "nope", "{}", "--timeout", "0.5")
        assert rc == 1 and "service 'nope' not found" in out
    finally:
        p.send_signal(signal.SIGINT)
        out, _ = p.communicate(timeout=60)
    assert p.returncode == 130, out


def test_record_then_play_is_indistinguishable(tmp_path):
    rec = tmp_path / "frames.mcap"
    toml = f"""
[topics]
frames = "lossless"
[[node]]
name = "rec"
module = "nodes.runtime.record"
params = {{path = "{rec}", topics = ["frames"]}}
[[node]]
name = "talker"
module = "rl_talker"
required = true
params = {{count = 30, size = 40000}}
outputs = {{out = "frames"}}
"""
    rc, out = launch(toml, tmp_path)
    assert rc == 0, out
    recorded = list(read_messages(rec))
    assert [decode(f).header.seq for _, _, f, _ in recorded] == list(range(30)), out
    assert recorded[0][3]["policy"] == "lossless"
    # replay into a listener of another run: it sees what it would have seen live
    rd2 = tmp_path / "run2"
    log = tmp_path / "l.log"
    lst = node(
        "rl_listener",
        "--name",
        "l",
        "-p",
        "expect=30",
        "-p",
        f"log={log}",
        "-i",
        "in=frames",
        run_dir=rd2,
    )
    assert wait_for(lambda: registry.subscribers(rd2, "frames"), 30)
    rc, out = regolab("--run-dir", str(rd2), "play", str(rec), "--rate", "0")
    assert rc == 0 and "played 30 message(s)" in out, out
    assert lst.wait(30) == 0
    got = read_log(log)
    assert [r["seq"] for r in got] == list(range(30))
    assert all(
        r["source"] == "talker" and r["arrays"]["gray"] == [[200, 200], r["seq"] % 256] for r in got
    )


def test_killed_recorder_leaves_a_readable_file(tmp_path, run_dir):
    path = tmp_path / "k.mcap"
    rec = node(
        "nodes.runtime.record",
        "--name",
        "rec",
        "-p",
        f"path={path}",
        "-p",
        'topics=["k"]',
        "-p",
        "chunk_s=0.2",
        run_dir=run_dir,
    )
    pub = Publisher(run_dir, "k", "lossless", node="src")
    assert pub.wait_for_subscribers(1, timeout=30)
    img = np.arange(300 * 300, dtype=np.uint32).astype(np.uint8).reshape(300, 300)
    for i in range(40):
        pub.send(
            "camera_frame",
            {
                "frame_id": f"{i}/cam0",
                "station": i,
                "camera": "cam0",
                "exposure_us": 1,
                "gain": 1,
                "x_axis": 0,
                "stamp_ns": i,
            },
            {"gray": img, "R": np.eye(3), "C": np.zeros(3)},
        )
        time.sleep(0.02)
    time.sleep(1.0)
    rec.send_signal(signal.SIGKILL)
    rec.wait(10)
    part = path.with_name(path.name + ".part")
    assert part.exists() and not path.exists()
    msgs = [decode(f) for _, _, f, _ in read_messages(part)]
    assert 20 <= len(msgs) <= 40
    assert [m.header.seq for m in msgs] == list(range(len(msgs)))
    np.testing.assert_array_equal(msgs[-1].gray, img)
    pub.close(0)
