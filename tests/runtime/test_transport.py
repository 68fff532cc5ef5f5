"""Topics between real processes: policies, late joiners, bad messages, gaps, tcp + CURVE."""

import subprocess
import threading
import time

import msgpack
import numpy as np
import pytest
import zmq.auth
from rt_helpers import PY, env, node, read_log, wait_for

from messages import encode
from nodes.runtime import Publisher, Subscriber, TransportError, call, registry
from nodes.runtime.keys import make_keys
from nodes.runtime.transport import (
    LatestPublisher,
    LatestSubscriber,
    LosslessPublisher,
    WorkPublisher,
    WorkSubscriber,
)


def test_lossless_throttles_sender_and_loses_nothing(run_dir):
    sub = Subscriber(run_dir, "chat", "lossless")
    talker = node(
        "rl_talker",
        "--name",
        "talker",
        "-p",
        "count=300",
        "-p",
        "size=20000",
        "-o",
        "out=chat",
        "--policy",
        "chat=lossless",
        run_dir=run_dir,
    )
    seqs = []
    while len(seqs) < 300:
        msg = sub.recv(timeout=30)
        assert msg is not None, f"only {len(seqs)} messages arrived"
        seqs.append(msg.header.seq)
        assert msg.station == msg.header.seq and msg.gray[0, 0] == msg.header.seq % 256
        if len(seqs) < 20:
            time.sleep(0.02)  # a slow subscriber: the talker must wait, not drop
    assert seqs == list(range(300)) and sub.gaps == 0
    assert sub.recv(timeout=0.5) is None  # takes the end-of-stream marker: the talker may go
    assert talker.wait(30) == 0
    sub.close()


def test_latest_keeps_only_the_newest(run_dir):
    pub = Publisher(run_dir, "live", "latest", node="cam")
    sub = Subscriber(run_dir, "live")  # policy found in the registry
    assert sub.policy == "latest"
    assert wait_for(lambda: pub.n_subscribers == 1, 5)
    taken = burst_then_take(pub, sub, 50)
    assert taken[-1] == 49 and len(taken) < 50  # the last one came; older ones were dropped
    assert sub.recv(timeout=0.3) is None
    assert sub.gaps == 0  # drops on a latest topic are not gaps
    sub.close()
    pub.close()


def burst_then_take(pub, sub, n: int) -> list[int]:
    """Send ``n`` messages at once on a latest topic, let them go through, then take until the
    last one comes (or 5 s pass): the ``n_items`` taken, in order."""
    for i in range(n):
        pub.send("pass_complete", {"pass_id": "x", "n_items": i, "what": "live"})
    time.sleep(0.2)  # the burst reaches the subscriber's one-message queue meanwhile
    taken: list[int] = []
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and (not taken or taken[-1] != n - 1):
        msg = sub.recv(timeout=0.5)
        if msg is not None:
            taken.append(msg.n_items)
    assert taken == sorted(set(taken)), f"taken out of order or twice: {taken}"
    return taken


def test_latest_sends_its_last_message_again_and_it_is_taken_once(run_dir):
    """ZeroMQ's CONFLATE queue can hold a message written while its reader looks at it until
    the next write (libzmq's dbuffer_t), so the publisher sends its last message again when
    the topic is idle; a raw SUB socket sees every copy, the subscriber hands it over once."""
    from nodes.runtime.transport import REPEAT_AFTER_S

    pub = Publisher(run_dir, "again", "latest", node="cam")
    sub = Subscriber(run_dir, "again")
    raw = zmq.Context.instance().socket(zmq.SUB)
    raw.setsockopt(zmq.SUBSCRIBE, b"")
    raw.connect(pub.endpoint)
    assert wait_for(lambda: pub.n_subscribers == 2, 5)
    probe = 0
    while not (raw.poll(20) and sub.recv(timeout=0.02) is not None):  # both subscribed
        probe += 1
        assert probe < 500, "the subscriptions never reached the publisher"
        pub.send("pass_complete", {"pass_id": "probe", "n_items": probe, "what": ""})
    time.sleep(sum(REPEAT_AFTER_S) + 0.3)  # the probes' repeats are over
    while raw.poll(0):
        raw.recv()
    t0 = time.monotonic()
    pub.send("pass_complete", {"pass_id": "x", "n_items": 7, "what": "last"})
    copies, times = [], []
    deadline = t0 + sum(REPEAT_AFTER_S) + 5
    while len(copies) <= len(REPEAT_AFTER_S) and raw.poll(
        max(1, int((deadline - time.monotonic()) * 1000))
    ):
        copies.append(raw.recv())
        times.append(time.monotonic() - t0)
    assert not raw.poll(500), "more copies than REPEAT_AFTER_S says"
    assert len(copies) == 1 + len(REPEAT_AFTER_S) and len(set(copies)) == 1, times
    assert times[1] >= REPEAT_AFTER_S[0] and times[2] >= sum(REPEAT_AFTER_S), times
    msg = sub.recv(timeout=1)
    assert msg.n_items == 7 and msg.what == "last"
    assert sub.recv(timeout=0.5) is None  # its copies were already in; none is handed over
    raw.close(0)
    sub.close()
    pub.close()


def test_work_is_load_balanced_and_lossless(run_dir, tmp_path):
    logs = [tmp_path / f"w{i}.log" for i in range(2)]
    workers = [
        node(
            "rl_listener",
            "--name",
            f"w.{i}",
            "-p",
            f"log={logs[i]}",
            "-p",
            "work_s=0.02",
            "-i",
            "in=jobs",
            "--policy",
            "jobs=work",
            run_dir=run_dir,
        )
        for i in range(2)
    ]
    pub = Publisher(run_dir, "jobs", "work", node="sched")
    # both replicas have asked for work before the jobs go out
    assert wait_for(lambda: pub.free_replicas() == 2, 30)
    for i in range(40):
        pub.send("pass_complete", {"pass_id": "p", "n_items": i, "what": "job"})
    got = wait_for(
        lambda: (lambda a, b: a + b if len(a + b) >= 40 else None)(
            read_log(logs[0]), read_log(logs[1])
        ),
        30,
    )
    items = sorted(r["fields"]["n_items"] for r in got)
    assert items == list(range(40))  # each job exactly once
    assert min(len(read_log(path)) for path in logs) >= 5  # both replicas worked
    pub.close()
    for w in workers:
        w.terminate()
        assert w.wait(10) == 0


def test_late_subscriber_gets_whole_messages_and_does_not_block(run_dir):
    talker = node(
        "rl_talker",
        "--name",
        "talker",
        "-p",
        "count=100000",
        "-p",
        "size=250000",
        "-p",
        "period=0.002",
        "-o",
        "out=frames",
        "--policy",
        "frames=latest",
        run_dir=run_dir,
    )
    time.sleep(1.0)
    sub = Subscriber(run_dir, "frames")
    for _ in range(5):
        msg = sub.recv(timeout=20)
        assert msg is not None and msg.gray.shape == (500, 500)
        assert (msg.gray == msg.header.seq % 256).all()  # not half of one and half of another
    sub.close()
    talker.terminate()
    assert talker.wait(10) == 0


def test_bad_message_is_dropped_and_node_goes_on(run_dir, tmp_path):
    log = tmp_path / "l.log"
    lst = node(
        "rl_listener",
        "--name",
        "l",
        "-p",
        f"log={log}",
        "-p",
        "expect=2",
        "-i",
        "in=chat",
        run_dir=run_dir,
    )
    pub = Publisher(run_dir, "chat", "lossless", node="evil")
    assert pub.wait_for_subscribers(1, timeout=30)
    pub.send_frames([b"\xc0garbage"])
    h = msgpack.unpackb(
        encode("pass_complete", {"pass_id": "a", "n_items": 1, "what": ""}, source="evil")[0]
    )
    del h["fields"]["what"]
    pub.send_frames([msgpack.packb(h)])  # a field missing
    pub.send("pass_complete", {"pass_id": "a", "n_items": 7, "what": "ok"})
    pub.send("pass_complete", {"pass_id": "a", "n_items": 8, "what": "ok"})
    out, _ = lst.communicate(timeout=30)
    assert lst.returncode == 0
    assert [r["fields"]["n_items"] for r in read_log(log)] == [7, 8]
    assert "dropped a bad message on chat" in out and "missing field 'what'" in out
    pub.close()


def test_sequence_gap_is_detected(run_dir):
    pub = Publisher(run_dir, "g", "lossless", node="p")
    sub = Subscriber(run_dir, "g")
    pub.send("pass_complete", {"pass_id": "a", "n_items": 0, "what": ""})
    pub.seq += 5  # as if five messages were lost on the way
    pub.send("pass_complete", {"pass_id": "a", "n_items": 1, "what": ""})
    assert sub.recv(timeout=5).header.seq == 0
    assert sub.recv(timeout=5).header.seq == 6
    assert sub.gaps == 1 and sub.lost == 5
    sub.close()
    pub.close()


def test_tcp_loopback(run_dir):
    pub = Publisher(run_dir, "t", "lossless", node="p", bind="tcp://127.0.0.1:*")
    assert pub.endpoint.startswith("tcp://127.0.0.1:")
    sub = Subscriber(run_dir, "t")
    data = np.arange(1000, dtype=np.float64)
    pub.send(
        "camera_pose",
        {
            "frame_id": "1/cam0",
            "station": 1,
            "camera": "cam0",
            "quality": "refined",
            "reprojection_rms_px": 0.2,
            "n_points": 3,
            "oriented": True,
        },
        {"R": np.eye(3), "C": data[:3], "covariance": data[:36].reshape(6, 6)},
    )
    msg = sub.recv(timeout=10)
    np.testing.assert_array_equal(msg.covariance, data[:36].reshape(6, 6))
    sub.close()
    pub.close()


def test_non_loopback_needs_keys(run_dir):
    with pytest.raises(TransportError, match="without CURVE keys"):
        Publisher(run_dir, "x", "lossless", bind="tcp://0.0.0.0:*")
    Publisher(run_dir, "x", "lossless", bind="tcp://0.0.0.0:*", insecure=True).close()


def test_curve_only_authorised_clients_receive(run_dir, tmp_path):
    keys, other = tmp_path / "keys", tmp_path / "other"
    make_keys(keys)
    make_keys(other)
    (other / "server.key").write_bytes(
        (keys / "server.key").read_bytes()
    )  # knows the server, not authorised
    pub = Publisher(run_dir, "sec", "lossless", node="p", bind="tcp://0.0.0.0:*", keys=keys)
    good = Subscriber(run_dir, "sec", keys=keys, register=False)
    bad = Subscriber(run_dir, "sec", keys=other, register=False)
    plain = Subscriber(run_dir, "sec", register=False)
    assert pub.wait_for_subscribers(1, timeout=10)
    time.sleep(0.5)
    for i in range(3):
        pub.send("pass_complete", {"pass_id": "s", "n_items": i, "what": "secret"})
    assert good.recv(timeout=5).n_items == 0
    assert bad.recv(timeout=1) is None
    assert plain.recv(timeout=0.5) is None
    assert pub.n_subscribers == 1
    for s in (good, bad, plain):
        s.close()
    pub.close()


def test_node_on_another_host_subscribes_by_endpoint_with_curve(run_dir, tmp_path):
    """A node started by hand elsewhere: its own run dir (it cannot see this one's registry),
    ``--input PORT=TOPIC@ENDPOINT`` and ``--server-key``; ``regolab echo --endpoint`` alike."""
    keys = tmp_path / "keys"
    while True:  # a key that begins with '-' (one in 85), which argparse took for an option
        make_keys(keys, force=True)
        server_key = zmq.auth.load_certificate(str(keys / "server.key"))[0].decode()
        if server_key.startswith("-"):
            break
    pub = Publisher(run_dir, "sec", "lossless", node="p", bind="tcp://0.0.0.0:*", keys=keys)
    port = pub.endpoint.rsplit(":", 1)[1]
    remote_dir = tmp_path / "remote"
    log = tmp_path / "remote.log"
    lst = node(
        "rl_listener",
        "--name",
        "far",
        "-p",
        f"log={log}",
        "-p",
        "expect=3",
        "-i",
        f"in=sec@tcp://127.0.0.2:{port}",
        "--server-key",
        f"sec={server_key}",
        "--keys",
        str(keys),
        run_dir=remote_dir,
    )
    assert pub.wait_for_subscribers(1, timeout=30)
    for i in range(3):
        pub.send("pass_complete", {"pass_id": "s", "n_items": i, "what": "far"})
    assert lst.wait(30) == 0
    assert [r["fields"]["n_items"] for r in read_log(log)] == [0, 1, 2]
    assert wait_for(lambda: pub.n_subscribers == 0, 10)  # the node is gone
    echo = subprocess.Popen(
        [
            PY,
            "-m",
            "nodes.runtime.cli",
            "--run-dir",
            str(tmp_path / "r2"),
            "echo",
            "sec",
            "-n",
            "1",
            "--timeout",
            "20",
            "--endpoint",
            f"tcp://127.0.0.2:{port}",
            "--server-key",
            server_key,
            "--keys",
            str(keys),
        ],
        env=env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert pub.wait_for_subscribers(1, timeout=30), echo.communicate(timeout=30)
    pub.send("pass_complete", {"pass_id": "s", "n_items": 7, "what": "far"})
    out, err = echo.communicate(timeout=30)
    assert echo.returncode == 0 and '"n_items": 7' in out, err
    from nodes.runtime import Node, ParamError

    with pytest.raises(ParamError, match="endpoint must be"):
        Node("x", {}, ["--input", "in=sec@udp://nowhere", "--run-dir", str(tmp_path / "r3")])
    pub.close()


def test_service_call_across_processes(run_dir):
    lst = node("rl_listener", "--name", "l", run_dir=run_dir)
    assert call(run_dir, "echo", {"a": [1, 2]}, timeout=30) == {"echo": {"a": [1, 2]}, "node": "l"}
    lst.terminate()
    assert lst.wait(10) == 0


def test_heartbeat_while_busy(run_dir):
    from nodes.runtime import registry

    lst = node("rl_listener", "--name", "busy", "-p", "work_s=4", "-i", "in=b", run_dir=run_dir)
    pub = Publisher(run_dir, "b", "lossless")
    assert pub.wait_for_subscribers(1, timeout=30)
    pub.send("pass_complete", {"pass_id": "a", "n_items": 0, "what": ""})
    time.sleep(1.0)  # now inside its 4 s computation
    t0 = registry.read_json(run_dir / "nodes" / "busy.json")["time"]
    time.sleep(2.0)
    hb = registry.read_json(run_dir / "nodes" / "busy.json")
    assert hb["time"] > t0 + 0.5 and hb["state"] == "ready"
    lst.terminate()
    assert lst.wait(15) == 0  # stops once its computation is over
    assert registry.read_json(run_dir / "nodes" / "busy.json")["state"] == "stopped"
    pub.close()


def test_subscriber_learns_the_policy_from_a_later_publisher(run_dir):
    sub = Subscriber(run_dir, "later")  # nothing known yet: provisional lossless
    assert sub.policy == "lossless"
    pub = Publisher(run_dir, "later", "latest", node="cam")
    sub.refresh()
    assert sub.policy == "latest" and sub.replaced
    assert wait_for(lambda: pub.n_subscribers == 1, 5)
    taken = burst_then_take(pub, sub, 5)
    assert taken[-1] == 4 and len(taken) < 5  # conflated: a latest socket now
    sub.close()
    pub.close()


def test_replicas_share_a_service(run_dir):
    from nodes.runtime import registry

    reps = [node("rl_listener", "--name", f"l.{i}", run_dir=run_dir) for i in range(2)]
    assert wait_for(lambda: len(registry.service_servers(run_dir, "echo")) == 2, 30)
    from nodes.runtime.services import ServiceClient

    client = ServiceClient(run_dir, "echo")
    names = {client.call({"i": i}, timeout=30)["node"] for i in range(6)}
    client.close()
    assert names == {"l.0", "l.1"}
    for r in reps:
        r.terminate()
        assert r.wait(10) == 0


def test_each_policy_has_its_class(run_dir):
    registry.write_json(run_dir / "launch.json", {"topics": {"cam": {"policy": "latest"}}})
    pub = Publisher(run_dir, "cam", node="cam")  # the launch file's policy
    sub = Subscriber(run_dir, "cam")
    assert isinstance(pub, LatestPublisher) and isinstance(sub, LatestSubscriber)
    assert isinstance(Publisher(run_dir, "other"), LosslessPublisher)  # nothing declared
    with pytest.raises(TransportError, match="LatestPublisher carries policy 'latest', not 'work'"):
        LatestPublisher(run_dir, "cam", "work")
    with pytest.raises(TransportError, match="unknown policy 'newest'"):
        Subscriber(run_dir, "cam", "newest")
    sub.close()
    pub.close()


def test_work_hands_a_busy_replica_nothing_more(run_dir):
    stop = threading.Event()
    pub = Publisher(run_dir, "jobs", "work", node="sched", stop_event=stop)
    sub = Subscriber(run_dir, "jobs")  # policy found in the registry
    assert isinstance(pub, WorkPublisher) and isinstance(sub, WorkSubscriber)
    assert pub.free_replicas() == 0
    sub.want()  # idle: asks for one message
    assert wait_for(lambda: pub.free_replicas() == 1, 5)
    pub.send("pass_complete", {"pass_id": "w", "n_items": 0, "what": "job"})
    assert pub.free_replicas() == 0  # given one, not asked again: it gets nothing more
    stop.set()
    with pytest.raises(TransportError, match="waiting for a free replica"):
        pub.send("pass_complete", {"pass_id": "w", "n_items": 1, "what": "job"})
    stop.clear()
    assert sub.recv(timeout=5).n_items == 0
    sub.want()  # taken: asks again
    assert wait_for(lambda: pub.free_replicas() == 1, 5)
    assert pub.flush(5)
    sub.close()  # says it leaves: no longer a replica to hand work to
    assert wait_for(lambda: pub.free_replicas() == 0 and pub.n_subscribers == 0, 5)
    pub.close()
