"""Large arrays through shared memory (nodes/runtime/shm.py) between real processes: intact,
reused, taken back from a killed reader, inline when the pool or /dev/shm is exhausted."""

import subprocess
import textwrap

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rt_helpers import PY, STARTED, env, node, read_log, wait_for

from messages import DecodeError
from nodes.runtime import Publisher, Subscriber, registry, shm  # noqa: F401

pytestmark = pytest.mark.skipif(shm.shm_dir() is None, reason=f"no writable {shm.shm_root()} here")

FRAME = {
    "frame_id": "0/cam0",
    "station": 0,
    "camera": "cam0",
    "exposure_us": 1,
    "gain": 1.0,
    "x_axis": 0.0,
    "stamp_ns": 0,
}


def frame(i, side=1000):
    return (
        {**FRAME, "station": i},
        {"gray": np.full((side, side), i % 256, np.uint8), "R": np.eye(3), "C": np.zeros(3)},
    )


def in_shm(arr) -> bool:
    """Whether a received array is a view on a shared-memory segment."""
    while arr is not None:
        if isinstance(arr, shm._Lease):
            return True
        arr = getattr(arr, "base", None) if not isinstance(arr, memoryview) else arr.obj
    return False


def run_segments(run_dir):
    d = shm.shm_root()
    return sorted(d.glob(shm.segment_prefix(run_dir) + "*")) if d.is_dir() else []


def test_large_frames_arrive_intact_and_fall_back_inline_when_all_segments_are_held(run_dir):
    sub = Subscriber(run_dir, "cam", "lossless")
    n = shm.POOL_SEGMENTS + 16
    talker = node(
        "rl_talker",
        "--name",
        "talker",
        "-p",
        f"count={n}",
        "-p",
        "size=1000000",
        "-o",
        "out=cam",
        "--policy",
        "cam=lossless",
        run_dir=run_dir,
    )
    held = []
    while len(held) < n:
        msg = sub.recv(timeout=30)
        assert msg is not None, f"only {len(held)} of {n} frames arrived"
        held.append(msg)  # kept: the talker cannot reuse their segments
    assert wait_for(lambda: len(run_segments(run_dir)) > 0 or talker.poll() is not None, 5)
    # every frame still holds its own pixels: no segment was reused under a held message
    for i, msg in enumerate(held):
        assert msg.station == i and msg.gray.shape == (1000, 1000)
        assert msg.gray.min() == msg.gray.max() == i % 256, f"frame {i} was overwritten"
    via = [in_shm(m.gray) for m in held]
    assert via[0] and sum(via) <= shm.POOL_SEGMENTS and not all(via), via
    assert sub.recv(timeout=0.5) is None  # the end-of-stream marker: the talker may close
    assert talker.wait(30) == 0
    assert run_segments(run_dir) == []  # a publisher that closed leaves no segment behind
    # mapped memory outlives the unlinked files
    assert held[0].gray[0, 0] == 0 and held[5].gray[-1, -1] == 5
    sub.close()


def test_segments_are_reused_when_readers_release_them(run_dir):
    pub = Publisher(run_dir, "cam", "lossless", node="cam")
    sub = Subscriber(run_dir, "cam", "lossless")
    assert pub.wait_for_subscribers(1, timeout=10)
    for i in range(60):
        f, a = frame(i, side=600)
        pub.send("camera_frame", f, a)
        msg = sub.recv(timeout=10)
        assert in_shm(msg.gray) and msg.gray[0, 0] == i % 256 and msg.gray[-1, -1] == i % 256
    del msg
    st = pub.pool.stats()
    assert st["sent"] == 60 and st["inline"] == 0 and st["segments"] <= 4, st
    sub.close()
    pub.close()


def test_an_array_kept_from_a_message_outlives_the_arrays_dropped_with_it(run_dir):
    # the two frames of a message share one segment: dropping one must not release it while
    # the other is still read (the fusion node keeps a depth map's frames, not its depth)
    pub = Publisher(run_dir, "pairs", "lossless", node="sched")
    sub = Subscriber(run_dir, "pairs", "lossless")
    assert pub.wait_for_subscribers(1, timeout=10)
    eye, zero = np.eye(3), np.zeros(3)
    kept, via = [], []
    for i in range(3 * shm.POOL_SEGMENTS):
        fields = {"pair_id": f"{i}", "pass_id": "p", "left_id": "a", "right_id": "b"}
        arrays = {
            "left": np.full((600, 600), i % 256, np.uint8),
            "right": np.full((600, 600), 255 - i % 256, np.uint8),
            **{"R_left": eye, "C_left": zero, "R_right": eye, "C_right": zero},
            **{"K": eye, "dist": np.zeros(5)},
        }
        pub.send("stereo_pair", {**fields, "camera": "cam0", "attempt": 0}, arrays)
        msg = sub.recv(timeout=10)
        assert msg is not None
        kept.append(msg.left)
        via.append(in_shm(msg.left))
        del msg  # the right frame and the message go
        sub.send_releases()
    for i, left in enumerate(kept):
        assert left.min() == left.max() == i % 256, f"pair {i}: its left frame was overwritten"
    # the kept frames hold their segments; once the pool is taken the rest came inline
    assert all(via[:4]) and not all(via), via
    sub.close()
    pub.close()


def test_loaned_array_is_sent_without_a_copy(run_dir):
    pub = Publisher(run_dir, "cam", "lossless", node="cam")
    sub = Subscriber(run_dir, "cam", "lossless")
    assert pub.wait_for_subscribers(1, timeout=10)
    for i in range(30):
        buf = pub.loan((512, 640), np.uint16)
        assert buf is not None and buf.dtype == np.uint16 and buf.flags.writeable
        buf[:] = np.arange(640, dtype=np.uint16) + i
        pub.send(
            "lander_image",
            {"t": float(i), "request_id": i, "altitude_m": 100.0, "render_s": 0.1},
            {"image": buf, "range": np.zeros((2, 2), np.float32), "R": np.eye(3), "C": np.zeros(3)},
        )
        msg = sub.recv(timeout=10)
        assert in_shm(msg.image)
        np.testing.assert_array_equal(msg.image[7], np.arange(640) + i)
    assert pub.pool.stats()["inline"] == 0
    sub.close()
    pub.close()


CHILD_HOLDS = textwrap.dedent("""
    import sys, time
    from nodes.runtime import Subscriber
    sub = Subscriber(sys.argv[1], "cam", "lossless")
    held = [sub.recv(timeout=30) for _ in range(5)]
    assert all(m is not None for m in held)
    print("held", flush=True)
    time.sleep(120)
""")


def test_segments_of_a_killed_reader_are_taken_back(run_dir):
    pub = Publisher(run_dir, "cam", "lossless", node="cam")
    child = subprocess.Popen(
        [PY, "-c", CHILD_HOLDS, str(run_dir)], env=env(), stdout=subprocess.PIPE, text=True
    )
    STARTED.append(child)
    assert pub.wait_for_subscribers(1, timeout=30)
    for i in range(5):
        f, a = frame(i)
        pub.send("camera_frame", f, a)
    assert child.stdout.readline().strip() == "held"
    assert pub.n_subscribers == 1 and pub.pool.stats()["busy"] == 5  # nothing released
    child.kill()
    child.wait(10)
    assert wait_for(lambda: pub.n_subscribers == 0, 10)
    assert pub.pool.stats()["busy"] == 0  # its pid is gone: free again
    pub.close()


def test_work_topic_hands_each_replica_its_frames_in_shared_memory(run_dir, tmp_path):
    logs = [tmp_path / f"w{i}.log" for i in range(2)]
    workers = [
        node(
            "rl_listener",
            "--name",
            f"w.{i}",
            "-p",
            f"log={logs[i]}",
            "-p",
            "work_s=0.01",
            "-i",
            "in=jobs",
            "--policy",
            "jobs=work",
            run_dir=run_dir,
        )
        for i in range(2)
    ]
    pub = Publisher(run_dir, "jobs", "work", node="sched")
    assert wait_for(lambda: len(registry.subscribers(run_dir, "jobs")) == 2, 30)
    for i in range(30):
        f, a = frame(i, side=400)
        pub.send("camera_frame", f, a)
    got = wait_for(
        lambda: (lambda r: r if len(r) >= 30 else None)(read_log(logs[0]) + read_log(logs[1])), 30
    )
    assert sorted(r["fields"]["station"] for r in got) == list(range(30))
    assert all(r["arrays"]["gray"][1] == r["fields"]["station"] % 256 for r in got)
    st = pub.pool.stats()
    assert st["sent"] == 30 and st["inline"] == 0, st
    pub.close()
    for w in workers:
        w.terminate()
        assert w.wait(10) == 0


def test_no_shared_memory_when_switched_off_or_full(run_dir, tmp_path, monkeypatch):
    monkeypatch.setenv("REGOLAB_SHM", "0")
    pub = Publisher(run_dir, "a", "lossless", node="cam")
    assert pub.pool is None
    pub.close()
    monkeypatch.delenv("REGOLAB_SHM")
    mnt = tmp_path / "shm"
    mnt.mkdir()
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=512k", "tmpfs", str(mnt)],
        capture_output=True,
        text=True,
    )
    if r.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {r.stderr.strip()}")
    try:
        monkeypatch.setenv("REGOLAB_SHM_DIR", str(mnt))
        pub = Publisher(run_dir, "b", "lossless", node="cam")
        sub = Subscriber(run_dir, "b", "lossless")
        assert pub.wait_for_subscribers(1, timeout=10)
        for i in range(5):
            f, a = frame(i, side=800)
            pub.send("camera_frame", f, a)  # 640 KB: no segment fits in 512 KB
            msg = sub.recv(timeout=10)
            assert not in_shm(msg.gray) and msg.gray[3, 3] == i
        assert pub.pool.stats()["inline"] >= 1 and pub.pool.stats()["sent"] == 0
        assert list(mnt.iterdir()) == []  # no half-made segment left
        sub.close()
        pub.close()
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_reader_not_listed_copies_and_detects_a_reused_segment(tmp_path):
    pool = shm.SegmentPool(shm.shm_root(), shm.segment_prefix(tmp_path))
    reader = shm.SegmentReader(b"r" * 8)
    a = np.arange(100_000, dtype=np.uint8)
    wire = pool.put([b"header", memoryview(a)], readers=set())  # nobody listed
    out = reader.open(wire)
    assert out[0] == b"header" and not in_shm(out[1]) and np.array_equal(out[1], a)
    wire2 = pool.put([b"header", memoryview(a[::-1].copy())], readers={b"r" * 8})
    with pytest.raises(DecodeError, match="reused"):
        reader.open(wire)  # the same segment, written again
    got = reader.open(wire2)
    assert in_shm(got[1]) and got[1][0] == a[-1]
    assert pool.stats()["busy"] == 1 and not reader.releases()
    del got
    for rel in reader.releases():  # the lease died: one release
        pool.release(rel)
    assert pool.stats()["busy"] == 0
    pool.close()
    with pytest.raises(DecodeError, match="publisher is gone"):
        shm.SegmentReader(b"s" * 8).open(wire2)  # a reader that had not mapped it yet


@settings(max_examples=300, deadline=None)
@given(
    st.binary(max_size=200)
    | st.builds(
        lambda *x: msgpack.packb(list(x)),
        st.binary(max_size=9),
        st.sampled_from(
            ["/etc/passwd", "/dev/shm", "/dev/shm/regolab-x", "/dev/shm/../etc/passwd", ""]
        ),
        st.integers(-2, 2**64 - 1),
        st.integers(-2, 2**64 - 1),
        st.lists(st.lists(st.integers(-1, 2**40), max_size=4), max_size=3),
        st.lists(st.binary(max_size=8), max_size=2) | st.integers(-(2**63), 2**63 - 1),
    )
)
def test_bad_descriptors_raise_only_decode_error(data):
    reader = shm.SegmentReader(b"t" * 8)
    try:
        reader.open([shm.SHM_MARK + data, b"h", b""])
    except DecodeError:
        pass
