"""The live viewer's cost to the chain: launch/acquire.toml (scale=small by default) without
the viewer, and with it and a Foxglove WebSocket client subscribed to every channel, taking
turns; prints each run's wall time, the medians and their ratio.

    .venv/bin/python tests/bench/bench_viewer.py [--runs 2] [--scale small]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from nodes.runtime import registry  # noqa: E402
from tests.e2e.runs import Run, free_port  # noqa: E402
from tests.viewer.foxglove_client import FoxgloveClient  # noqa: E402


def client(run_dir: Path, stop: threading.Event, counts: dict) -> None:
    where = run_dir / "viewer" / "viewer.json"
    while not where.exists() and not stop.is_set():
        time.sleep(0.05)
    info = registry.read_json(where)
    if not info:
        return
    cli = FoxgloveClient(info["url"])
    try:

        def every(got):
            counts.update({k: len(v) for k, v in got.items()})
            return stop.is_set()

        # every channel the viewer may advertise in an acquisition
        topics = [
            "/tf",
            "/camera/cam0/gray",
            "/camera/cam1/gray",
            "/camera/cam0/gray/calibration",
            "/camera/cam1/gray/calibration",
            "/motion/axis_state/axis_state",
            "/motion/events/scan_event",
            "/camera/events/scan_event",
        ]
        cli.collect(topics, until=every, timeout=3600)
    finally:
        cli.close()


def one(scale: str, viewer: bool, tmp: Path, i: int) -> tuple[float, int, str]:
    out = tmp / f"{'v' if viewer else 'n'}{i}"
    args = [f"out={out}", f"scale={scale}", f"can_port={free_port()}"]
    if viewer:
        args += ["viewer=true", f"viewer_port={free_port()}"]
    stop = threading.Event()
    counts: dict[str, int] = {}
    t0 = time.monotonic()
    run = Run("launch/acquire.toml", out / ".run", *args)
    th = threading.Thread(target=client, args=(out / ".run", stop, counts), daemon=True)
    if viewer:
        th.start()
    try:
        rc = run.wait(1800)
    finally:
        stop.set()
        run.kill()
    dt = time.monotonic() - t0
    if rc != 0:
        raise SystemExit(f"run {out} ended {rc}:\n{run.tail()}")
    cpu = [line.rsplit(";", 1)[-1].strip() for line in run.lines if "viewer message(s)" in line]
    return dt, sum(counts.values()), (cpu or ["?"])[0]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=2)
    ap.add_argument("--scale", default="small")
    a = ap.parse_args()
    rows: dict[bool, list[float]] = {False: [], True: []}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(a.runs):
            for viewer in (False, True):
                dt, n, cpu = one(a.scale, viewer, Path(tmp), i)
                rows[viewer].append(dt)
                print(
                    f"run {i} viewer={'on ' if viewer else 'off'}  {dt:6.1f} s"
                    + (f"  {n} messages decoded by the client, viewer {cpu}" if viewer else ""),
                    flush=True,
                )
    off, on = statistics.median(rows[False]), statistics.median(rows[True])
    print(f"\n| acquire.toml scale={a.scale} | median wall time | runs |\n| --- | --- | --- |")
    print(f"| without the viewer | {off:.1f} s | {len(rows[False])} |")
    print(f"| with the viewer and a client on every channel | {on:.1f} s | {len(rows[True])} |")
    print(f"| ratio with / without | {on / off:.2f} | |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
