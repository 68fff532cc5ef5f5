"""GigE Vision acquisition benchmark: five 1360 x 1024 Aravis fake cameras over loopback.

Per station the genicam backend triggers all five cameras together and takes each one's
frame (the camera node's ``capture_triggered``: an incomplete frame is triggered again, and
its latency counts from the last trigger): trigger-to-frame latency p50 / p99 per frame and
frames per second. References in the same run: the same cameras captured one after the
other (trigger, wait, next camera), and all five together with standard-MTU packets (1400
bytes instead of loopback's jumbo 16000). Prints a table; ratio = reference / ours.

The fake camera answers a software trigger only on its 25 Hz frame clock, so up to 40 ms of
each latency is the fake's own; a real camera starts exposing within microseconds.
"""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from nodes.camera.__main__ import capture_triggered  # noqa: E402
from nodes.camera.aravis import AravisBackend, GigeSettings  # noqa: E402
from sim import fake_gige as fg  # noqa: E402

N_CAMS, N_STATIONS, SIZE = 5, 30, (1360, 1024)
log = logging.getLogger("bench_genicam")


def run(b: AravisBackend, names: list[str], together: bool) -> tuple[list[float], float]:
    """Latencies (ms, trigger to frame in hand) and frames per second over N_STATIONS."""
    lat = []
    t0 = time.perf_counter()
    for st in range(N_STATIONS):
        groups = [names] if together else [[c] for c in names]
        for g in groups:
            frames, err, _ = capture_triggered(b, g, st, 10, log)  # the node's own path
            if err:
                raise RuntimeError(err)
            lat += [(s["received_ns"] - s["trigger_ns"]) / 1e6 for _, s, _ in frames]
    return lat, N_STATIONS * len(names) / (time.perf_counter() - t0)


def main() -> int:
    reason = fg.unavailable_reason()
    if reason:
        print(f"bench_genicam: skipped: {reason}")
        return 0
    logging.basicConfig(level=logging.WARNING)
    names = [f"cam{i}" for i in range(N_CAMS)]
    procs = [fg.start(fg.free_address(60 + i), f"BENCH-{c}") for i, c in enumerate(names)]
    rows = []
    try:
        for label, packet, together in (
            ("regolab: all five together, 16000 B packets", 16000, True),
            ("reference: one camera after another, 16000 B", 16000, False),
            ("reference: all five together, 1400 B packets", 1400, True),
        ):
            b = AravisBackend(
                {c: f"BENCH-{c}" for c in names},
                {c: SIZE for c in names},
                GigeSettings(pixel_format="BayerRG8", packet_size=packet, frame_timeout_s=5.0),
            )
            try:
                lat, fps = run(b, names, together)
                inc = sum(v["incomplete"] for v in b.stats().values())
            finally:
                b.close()
            rows.append((label, np.percentile(lat, 50), np.percentile(lat, 99), fps, inc))
    finally:
        for p in procs:
            p.kill()
            p.wait(5)
    print(
        f"\n{N_CAMS} fake GigE Vision cameras, {SIZE[0]}x{SIZE[1]} BayerRG8, "
        f"{N_STATIONS} stations, loopback"
    )
    print(f"{'':48s} {'p50 ms':>8s} {'p99 ms':>8s} {'fps':>7s} {'incomplete':>10s}")
    for label, p50, p99, fps, inc in rows:
        print(f"{label:48s} {p50:8.1f} {p99:8.1f} {fps:7.1f} {inc:10d}")
    ours = rows[0]
    for label, _p50, p99, fps, _ in rows[1:]:
        print(
            f"ratio ours / {label.split(': ', 1)[1]}: fps x{ours[3] / fps:.2f}, "
            f"p99 latency x{ours[2] / p99:.2f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
