"""Motion benchmark: SDO round trip, time per station, scan time, over the real hub.

References in the same run: the SDO round trip against a raw python-can expedited upload
(no canopen), the station and scan times against the ideal trapezoid (d/v + v/a per move)
of the profile the drives run. Prints a table; ratio = measured / reference.
"""

from __future__ import annotations

import statistics
import struct
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

import can  # noqa: E402
import canopen  # noqa: E402

from nodes.lib.canbus import open_bus  # noqa: E402
from nodes.motion.beam import Arrived, Homed, open_beam  # noqa: E402
from tests.motion.mo_helpers import OUR_EDS, Procs  # noqa: E402

N_SDO = 300
STATIONS = [0.2 + 0.15 * i for i in range(8)]
V, A = 0.25, 0.5  # m/s, m/s^2: the motion node's defaults


def raw_sdo_upload(bus, node_id, index, sub):
    req = can.Message(
        arbitration_id=0x600 + node_id,
        is_extended_id=False,
        data=struct.pack("<BHB4x", 0x40, index, sub),
    )
    bus.send(req)
    while True:
        m = bus.recv(1.0)
        if m is None:
            raise TimeoutError("no SDO response")
        if m.arbitration_id == 0x580 + node_id:
            return m.data


def trapezoid(d, v, a):
    return d / v + v / a if d > v * v / a else 2 * (d / a) ** 0.5


def plot(trace, path: Path) -> Path:
    """Axis positions and their skew over time (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    tr = np.array(trace)
    t = tr[:, 0] - tr[0, 0]
    fig, (a1, a2) = plt.subplots(2, 1, sharex=True, figsize=(8, 5))
    a1.plot(t, tr[:, 1], label="axis a")
    a1.plot(t, tr[:, 2], "--", label="axis b")
    a1.set_ylabel("position (m)")
    a1.legend()
    a2.plot(t, (tr[:, 1] - tr[:, 2]) * 1e3)
    a2.set_ylabel("a - b (mm)")
    a2.set_xlabel("time (s)")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def main() -> int:
    tmp = Path(tempfile.mkdtemp(prefix="bench_motion_"))
    procs = Procs(tmp)
    rows = []
    try:
        procs.hub()
        procs.drive("drive_a", 1, OUR_EDS, 0.2)
        procs.drive("drive_b", 2, OUR_EDS, 0.2)
        time.sleep(2.0)
        # SDO round trip: canopen client vs raw frames
        raw = open_bus("remote", procs.channel)
        for _ in range(20):
            raw_sdo_upload(raw, 1, 0x6041, 0)
        t = []
        for _ in range(N_SDO):
            t0 = time.perf_counter()
            raw_sdo_upload(raw, 1, 0x6041, 0)
            t.append(time.perf_counter() - t0)
        raw.shutdown()
        ref_sdo = statistics.median(t)
        net = canopen.Network(open_bus("remote", procs.channel))
        node = canopen.RemoteNode(1, OUR_EDS)
        net.add_node(node)
        net.connect()
        for _ in range(20):
            node.sdo.upload(0x6041, 0)
        t = []
        for _ in range(N_SDO):
            t0 = time.perf_counter()
            node.sdo.upload(0x6041, 0)
            t.append(time.perf_counter() - t0)
        net.disconnect()
        sdo = statistics.median(t)
        rows.append(("SDO round trip (median, ms)", sdo * 1e3, ref_sdo * 1e3, "raw python-can"))
        # stations and scan
        net, beam = open_beam(
            "remote", procs.channel, [("a", 1, OUR_EDS), ("b", 2, OUR_EDS)], counts_per_metre=100000
        )
        from nodes.motion.__main__ import PARAMS, _settings
        from nodes.runtime.params import defaults

        p = defaults(PARAMS)
        for ax in beam.axes:
            ax.settings = _settings(p)
        beam.boot()
        beam.start_home()

        trace = []

        def wait(kind):
            while True:
                trace.append((time.perf_counter(), *beam.positions_m()))
                for ev in beam.step():
                    if isinstance(ev, kind):
                        return ev
                    raise RuntimeError(f"unexpected {ev}")
                time.sleep(0.01)

        wait(Homed)
        t_scan0 = time.perf_counter()
        per, ideal, x = [], [], 0.0
        for s in STATIONS:
            t0 = time.perf_counter()
            beam.start_move(s)
            wait(Arrived)
            per.append(time.perf_counter() - t0)
            ideal.append(trapezoid(abs(s - x), V, A))
            x = s
        scan = time.perf_counter() - t_scan0
        net.sync.stop()
        net.disconnect()
        rows.append(
            (
                "time per station 0.15 m (median, s)",
                statistics.median(per[1:]),
                statistics.median(ideal[1:]),
                "ideal trapezoid",
            )
        )
        rows.append((f"scan of {len(STATIONS)} stations (s)", scan, sum(ideal), "ideal trapezoids"))
        rows.append(("max skew seen (mm)", beam.max_skew_seen_m * 1e3, 2.0, "bound"))
        png = plot(trace, ROOT / "out" / "bench" / "motion_scan.png")
    finally:
        procs.close()
    print(f"{'figure':40s} {'measured':>10s} {'reference':>10s} {'ratio':>7s}  reference")
    for name, m, r, what in rows:
        print(f"{name:40s} {m:10.3f} {r:10.3f} {m / r:7.2f}  {what}")
    print(f"axis positions and skew over the scan: {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
