"""``python -m sim.drive``: one simulated CiA 402 drive process on a CAN bus."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from typing import TYPE_CHECKING

from nodes.lib.datasets import DRIVE_EDS

if TYPE_CHECKING:
    from sim.drive.node import SimDrive

EDS_DEFAULT = str(DRIVE_EDS)

PARAMS = {
    "interface": (str, "remote"),
    "channel": (str, None),
    "node_id": (int, None),
    "eds": (str, EDS_DEFAULT),
    "heartbeat_ms": (int, 100),
    "tick_s": (float, 0.005),
    "phys_m": (float, 0.3),  # where the axis stands at power-on (from the switch)
    "counts_per_metre": (float, 100000.0),
    "state_file": (str, ""),
}


def _run(params: dict, log) -> SimDrive:
    from nodes.lib.canbus import open_bus
    from sim.drive.node import SimDrive

    bus = open_bus(params["interface"], params["channel"], stamp_frames=True)
    drive = SimDrive(
        bus,
        params["node_id"],
        params["eds"],
        phys_counts=params["phys_m"] * params["counts_per_metre"],
        heartbeat_ms=params["heartbeat_ms"],
        tick_s=params["tick_s"],
        state_file=params["state_file"] or None,
    )
    log.info(
        "drive node %d on %s %s from %s",
        params["node_id"],
        params["interface"],
        params["channel"],
        params["eds"],
    )
    return drive


def main(argv=None) -> int:
    try:
        from nodes.runtime import Node
    except ImportError:
        return _main_without_runtime(argv)
    import threading

    node = Node("drive", PARAMS, argv)
    logging.getLogger("canopen").setLevel(logging.WARNING)
    drive = _run(node.params, node.log)
    t = threading.Thread(target=drive.run, name="drive", daemon=True)
    t.start()
    node.service(f"{node.name}/inject", lambda body: drive.inject(str(body.get("fault", ""))))
    node.service(f"{node.name}/status", lambda body: drive.status())
    node.ready()
    for _ in node.events():
        pass
    drive.stop()
    t.join(2)
    drive.close()
    return 0


def _main_without_runtime(argv) -> int:
    ap = argparse.ArgumentParser("python -m sim.drive")
    for name, (typ, default) in PARAMS.items():
        ap.add_argument(
            "--" + name.replace("_", "-"),
            dest=name,
            type=typ,
            default=default,
            required=default is None,
        )
    params = vars(ap.parse_args(argv))
    logging.basicConfig(level=logging.INFO, format="%(asctime)s drive %(levelname)s %(message)s")
    logging.getLogger("canopen").setLevel(logging.WARNING)
    logging.getLogger("can").setLevel(logging.WARNING)
    drive = _run(params, logging.getLogger("sim.drive"))
    signal.signal(signal.SIGTERM, lambda *a: drive.stop())
    signal.signal(signal.SIGINT, lambda *a: drive.stop())
    drive.run()
    drive.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
