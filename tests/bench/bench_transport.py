"""Transport benchmark: the runtime's own Publisher/Subscriber between two processes.

1 KiB, 1.4 MB (a 1360x1024 8-bit frame) and 6 MiB camera_frame messages over ipc:// and
tcp://127.0.0.1, lossless policy. Over ipc, arrays of 64 KiB and more go through shared
memory (``nodes/runtime/shm.py``: one copy into a reused segment); the ``ipc-loan`` rows send
frames written straight into a segment (``Publisher.loan``, no copy at all); the ``ipc-zmq``
rows are the ZeroMQ-only path (``REGOLAB_SHM=0``) in the same run. Measured: one-way latency
p50/p99 (one message in flight, the receiver acknowledges each; CLOCK_MONOTONIC is one clock
for both processes), sustained throughput (back-to-back sends), and numpy memcpy bandwidth of
the same sizes in this run as the reference. Targets (issue #2): 6 MiB over ipc p50 <= 3 ms,
throughput >= 0.5x memcpy.

    .venv/bin/python tests/bench/bench_transport.py [--quick]
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from nodes.runtime import Publisher, Subscriber  # noqa: E402

SIZES = [("1 KiB", (32, 32)), ("1.4 MB", (1024, 1360)), ("6 MiB", (2048, 3072))]
WARM = 20  # throughput is timed after these: the pool's segments are made once, then reused
COUNTS = {"1 KiB": (400, 4000), "1.4 MB": (100, 200), "6 MiB": (60, 100)}


def frame(gray, i):
    return (
        {
            "frame_id": f"{i}/cam0",
            "station": i,
            "camera": "cam0",
            "exposure_us": 1,
            "gain": 1.0,
            "x_axis": 0.0,
            "stamp_ns": i,
        },
        {"gray": gray, "R": np.eye(3), "C": np.zeros(3)},
    )


def sender(run_dir, transport, label, shape):
    n_lat, n_thr = COUNTS[label]
    bind = "tcp://127.0.0.1:*" if transport.startswith("tcp") else None
    pub = Publisher(run_dir, "bench/data", "lossless", node="sender", bind=bind)
    ack = Subscriber(run_dir, "bench/ack", "lossless", node="sender")
    if not pub.wait_for_subscribers(1, timeout=60):
        raise SystemExit("no receiver")
    gray = np.random.default_rng(0).integers(0, 255, shape, dtype=np.uint8)
    for i in range(n_lat):
        f, a = frame(gray, i)
        pub.send("camera_frame", f, a)
        if ack.recv(timeout=30) is None:
            raise SystemExit("no ack")
    for i in range(WARM + n_thr):
        f, a = frame(gray, i)
        if transport == "ipc-loan":
            # zero-copy: the producer writes its frame straight into shared memory (here it
            # stamps it: the pixels are the producer's own work in every row alike)
            buf = pub.loan(shape, np.uint8)
            if buf is None:
                buf = gray.copy()
            buf[0, :4] = i % 251
            a["gray"] = buf
        pub.send("camera_frame", f, a)
    ack.recv(timeout=60)
    stats = pub.pool.stats() if pub.pool is not None else {"sent": 0, "inline": 0}
    (Path(run_dir) / "pool.json").write_text(json.dumps(stats))
    ack.close()
    pub.close()


def receiver(run_dir, transport, label, shape):
    n_lat, n_thr = COUNTS[label]
    sub = Subscriber(run_dir, "bench/data", "lossless", node="receiver")
    ack = Publisher(run_dir, "bench/ack", "lossless", node="receiver")
    child = subprocess.Popen(
        [
            sys.executable,
            __file__,
            "--sender",
            str(run_dir),
            transport,
            label,
            str(n_lat),
            str(n_thr),
        ],
        env={
            **os.environ,
            "PYTHONPATH": str(ROOT),
            **({"REGOLAB_SHM": "0"} if transport == "ipc-zmq" else {}),
        },
    )
    lat = []
    for i in range(n_lat):
        msg = sub.recv(timeout=60)
        lat.append((time.monotonic_ns() - msg.header.mono_ns) / 1e6)
        assert msg.gray.shape == shape
        ack.send("pass_complete", {"pass_id": "b", "n_items": i, "what": "ack"})
    for i in range(WARM + n_thr):
        msg = sub.recv(timeout=60)
        if i == WARM:
            t0 = time.perf_counter()
        assert msg.gray.shape == shape
    dt = time.perf_counter() - t0
    ack.send("pass_complete", {"pass_id": "b", "n_items": -1, "what": "done"})
    sub.recv(timeout=2)  # takes the sender's end-of-stream marker
    child.wait(60)
    pool = json.loads((Path(run_dir) / "pool.json").read_text())
    sub.close()
    ack.close()
    lat = np.array(lat[max(5, n_lat // 20) :])  # drop the warm-up
    nbytes = int(np.prod(shape))
    via_shm = pool["sent"] / (n_lat + WARM + n_thr)
    return np.percentile(lat, 50), np.percentile(lat, 99), n_thr * nbytes / dt, n_thr / dt, via_shm


def memcpy_bandwidth(nbytes, repeat=50):
    src = np.random.default_rng(1).integers(0, 255, nbytes, dtype=np.uint8)
    dst = np.empty_like(src)
    np.copyto(dst, src)
    best = []
    for _ in range(repeat):
        t = time.perf_counter()
        np.copyto(dst, src)
        best.append(time.perf_counter() - t)
    # the best of the repeats: on a shared machine the median measures the neighbours
    return nbytes / np.min(best)


def main():
    if len(sys.argv) > 1 and sys.argv[1] == "--sender":
        label = sys.argv[4]
        COUNTS[label] = (int(sys.argv[5]), int(sys.argv[6]))  # the receiver's (--quick)
        sender(sys.argv[2], sys.argv[3], label, dict(SIZES)[label])
        return 0
    if "--quick" in sys.argv:
        for k, (a, b) in COUNTS.items():
            COUNTS[k] = (max(20, a // 4), max(20, b // 4))
    print("regolab transport benchmark: runtime Publisher/Subscriber, lossless, 2 processes")
    dram = memcpy_bandwidth(256 << 20, repeat=5)
    print(
        f"numpy memcpy reference: of each message size (cache-warm) below; of 256 MiB (DRAM) "
        f"{dram / 1e6:.0f} MB/s"
    )
    print(
        f"{'transport':<9} {'size':>7} {'p50 ms':>8} {'p99 ms':>8} {'MB/s':>9} {'msg/s':>9} "
        f"{'memcpy MB/s':>12} {'ratio':>6} {'vs DRAM':>8} {'via shm':>8}"
    )
    results = {}
    # ipc: shared memory for the large arrays (one copy); ipc-loan: written into shared
    # memory by the producer (no copy); ipc-zmq: the same without shared memory (REGOLAB_SHM=0)
    rows = [("ipc", label, shape) for label, shape in SIZES]
    rows += [(t, label, shape) for t in ("ipc-loan", "ipc-zmq") for label, shape in SIZES[1:]]
    rows += [("tcp", label, shape) for label, shape in SIZES]
    for transport, label, shape in rows:
        run_dir = Path(tempfile.mkdtemp(prefix="rlbench-"))
        try:
            p50, p99, bw, rate, via_shm = receiver(run_dir, transport, label, shape)
        finally:
            shutil.rmtree(run_dir, ignore_errors=True)
        ref = memcpy_bandwidth(int(np.prod(shape)))
        results[(transport, label)] = (p50, bw / ref, bw / dram)
        print(
            f"{transport:<9} {label:>7} {p50:>8.3f} {p99:>8.3f} {bw / 1e6:>9.1f} {rate:>9.0f} "
            f"{ref / 1e6:>12.1f} {bw / ref:>6.2f} {bw / dram:>8.2f} {via_shm:>8.0%}",
            flush=True,
        )
    for label in ("1.4 MB", "6 MiB"):
        zmq_only = results[("ipc-zmq", label)][1]
        print(
            f"shared memory vs ZeroMQ only, {label}: "
            f"throughput x{results[('ipc', label)][1] / zmq_only:.2f} (copy), "
            f"x{results[('ipc-loan', label)][1] / zmq_only:.2f} (loan)"
        )
    for row in ("ipc", "ipc-loan"):
        p50, ratio, ratio_dram = results[(row, "6 MiB")]
        print(
            f"target 6 MiB {row}: p50 {p50:.2f} ms (<= 3 ms: {'met' if p50 <= 3 else 'NOT met'}), "
            f"throughput {ratio:.2f} x memcpy of 6 MiB "
            f"(>= 0.5: {'met' if ratio >= 0.5 else 'NOT met'}), "
            f"{ratio_dram:.2f} x DRAM memcpy"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
