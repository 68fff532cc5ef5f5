"""One launch file across two hosts (``[hosts]``, ``host`` in a node block), in real
processes on the two-host rig: topics both ways over tcp with the run's CURVE keys, found
through the launcher (B has its own run directory: no file of the run is shared),
``regolab nodes`` / ``topics`` / ``echo`` on A showing B's nodes and topics, a subscriber
without the run's keys getting nothing, and a launcher killed with SIGKILL leaving no
process on either host."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from . import rig as rigmod
from .launching import LaunchOnA, hosts_table

STOP_TIMEOUT = (3.0, 2.0)
N = 20

pytestmark = pytest.mark.timeout(180)


def launch_file(two_hosts, folder: Path) -> Path:
    text = f"""
stop_timeout = {list(STOP_TIMEOUT)}
{hosts_table(two_hosts)}

[[node]]
name = "listener_b"
module = "tests.runtime.fixtures.rl_listener"
host = "b"
params = {{log = "listener_b.jsonl"}}
inputs = {{in = "talk/a"}}

[[node]]
name = "talker_b"
module = "tests.runtime.fixtures.rl_talker"
host = "b"
params = {{count = 100000, period = 0.1}}
outputs = {{out = "talk/b"}}

[[node]]
name = "listener_a"
module = "tests.runtime.fixtures.rl_listener"
params = {{log = "listener_a.jsonl"}}
inputs = {{in = "talk/b"}}

[[node]]
name = "talker_a"
module = "tests.runtime.fixtures.rl_talker"
params = {{count = {N}, period = 0.05, linger = true}}
outputs = {{out = "talk/a"}}
"""
    path = folder / "two_hosts.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def running(two_hosts, tmp_path_factory):
    folder = tmp_path_factory.mktemp("launch_hosts")
    run = LaunchOnA(two_hosts, launch_file(two_hosts, folder), folder)
    try:
        run.wait_for("all 4 process(es) up", 90)
        yield run, folder
    finally:
        run.close()


def received(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def test_messages_cross_both_ways_on_curve_tcp(running, two_hosts):
    run, folder = running
    deadline = time.monotonic() + 30
    on_b = two_hosts.checkout_b / "listener_b.jsonl"  # B's own folder: the node's cwd there
    while time.monotonic() < deadline and (
        len(received(on_b)) < N or len(received(folder / "listener_a.jsonl")) < 5
    ):
        time.sleep(0.2)
    got_b = received(on_b)
    assert [m["fields"]["n_items"] for m in got_b] == list(range(N))
    assert {m["source"] for m in got_b} == {"talker_a"}
    got_a = received(folder / "listener_a.jsonl")
    assert len(got_a) >= 5 and {m["source"] for m in got_a} == {"talker_b"}
    topics = run.regolab("topics", "--endpoints").stdout
    # each publisher at its own host's address, with a CURVE server key
    for topic, addr in (("talk/a", rigmod.ADDR_A), ("talk/b", rigmod.ADDR_B)):
        lines = topics.splitlines()
        at = next((i for i, line in enumerate(lines) if line.startswith(topic)), None)
        assert at is not None, topics
        assert f"tcp://{addr}:" in lines[at + 1] and "server key" in lines[at + 1], topics
    assert not (folder / "listener_b.jsonl").exists()  # nothing written across


def test_nodes_and_echo_on_a_show_host_b(running):
    run, _ = running
    nodes = run.regolab("nodes").stdout
    rows = {line.split()[0]: line for line in nodes.splitlines()[2:] if line.strip()}
    assert {"listener_b", "talker_b", "listener_a", "talker_a"} <= set(rows), nodes
    for name in ("talker_b", "listener_b"):
        cols = rows[name].split()
        assert cols[1] == "b" and cols[4] == "yes", nodes  # host, alive
    assert rows["talker_a"].split()[1] != "b", nodes
    # the run's keys found in its run dir: no --keys needed on the launcher's host
    echo = run.regolab("echo", "talk/b", "-n", "2")
    assert echo.returncode == 0, echo.stderr
    msgs = [json.loads(line) for line in echo.stdout.splitlines() if line.startswith("{")]
    assert len(msgs) == 2 and all(m["source"] == "talker_b" for m in msgs), echo.stdout
    hz = run.regolab("hz", "talk/b", "-n", "2")
    rates = [float(line.split()[1]) for line in hz.stdout.splitlines() if " Hz " in line]
    assert hz.returncode == 0 and rates and rates[-1] > 0, hz.stdout + hz.stderr


def test_a_subscriber_without_the_runs_keys_gets_nothing(running, tmp_path):
    run, _ = running
    from nodes.runtime import registry

    pub = next(p for p in registry.publishers(run.run_dir, "talk/b"))
    code = f"""
import os, zmq, zmq.auth
ctx = zmq.Context()
out = {{}}
kinds = (("stranger", {str(tmp_path / "stranger")!r}), ("member", {str(run.run_dir / "keys")!r}))
for name, keys in kinds:
    if name == "stranger":  # a key pair of its own, not one the publishers authorised
        os.makedirs(keys)
        zmq.auth.create_certificates(keys, "client")
    pub, sec = zmq.auth.load_certificate(keys + "/client.key_secret")
    s = ctx.socket(zmq.XSUB)
    s.curve_publickey, s.curve_secretkey = pub, sec
    s.curve_serverkey = {pub["server_key"]!r}.encode()
    s.connect({pub["endpoint"]!r})
    s.send(b"\\x01")
    got = 0
    if s.poll(4000):
        got = len(s.recv_multipart())
    out[name] = got
    s.close(0)
print(out)
"""
    res = subprocess.run(
        run.rig.in_a([sys.executable, "-c", code]), capture_output=True, text=True, timeout=60
    )
    assert res.returncode == 0, res.stderr
    out = eval(res.stdout.strip().splitlines()[-1])  # {'stranger': n, 'member': n}
    assert out["member"] > 0  # the same socket with the run's keys does get the topic
    assert out["stranger"] == 0


def test_sigkilled_launcher_leaves_no_process_on_either_host(running, two_hosts):
    run, _ = running
    launcher = psutil.Process(run.proc.pid)
    on_a = [c.pid for c in launcher.children(recursive=True)]
    on_b = two_hosts.b_processes()
    assert len(on_b) >= 3  # the agent, talker_b, listener_b
    run.proc.send_signal(signal.SIGKILL)
    t0 = time.monotonic()
    limit = sum(STOP_TIMEOUT) + 5.0
    while time.monotonic() - t0 < limit:
        left = [
            p
            for p in on_a + on_b
            if psutil.pid_exists(p) and psutil.Process(p).status() != psutil.STATUS_ZOMBIE
        ]
        if not left:
            break
        time.sleep(0.1)
    assert not left, [psutil.Process(p).cmdline() for p in left]
    assert not list(two_hosts.tmp_b.glob("**/remote-*"))  # B's run directory is gone too
