"""The report node: times the stages of a run from its events, then writes the report.

Inputs (any number of topics on port ``events``): the chain's event topics. A stage's time
is stamped when its event first arrives. When the event named by ``until`` arrives
(``descent``: the lander camera's ``pass_complete`` of its descent; ``tiles``:
``tiles_ready``; ``dem``: the final ``dem_update``), the report is built from ``out`` and the
node exits 0, which ends a run in which it is ``required``. The preview pass is waited for
too: a depth map lost with a killed matcher is re-sent late, maybe after the descent.
Stopped before (by the launcher: a stage ended the run, the watchdog, Ctrl-C), it reports
what the run has, with the launcher's reason under ``ended``, and exits 1. For the watchdog
(``nodes.runtime.watchdog``) it waits for the stages still to come; any event is progress.
"""

from __future__ import annotations

import signal
import sys
import time

from nodes.report.build import build_report, headline
from nodes.runtime import Node, Param
from nodes.runtime.watchdog import Progress, read_stop

UNTIL = {"descent": "descent", "tiles": "tiles", "dem": "final DEM"}  # param -> stage
PARAMS = {
    "out": Param(str, None, "the run's folder: report.json and report.html go there"),
    "until": Param(str, "descent", "the stage whose event ends the run", choices=list(UNTIL)),
}

# (message type, field test) -> stage name; stage times are seconds since the node started
STAGES = [
    ("scan_event", lambda f: f["event"] == "started", "scan started"),
    ("scan_event", lambda f: f["event"] == "done", "scan done"),
    (
        "pass_complete",
        lambda f: f["pass_id"] == "preview" and f.get("what") != "descent",
        "stereo preview pass",
    ),
    ("dem_update", lambda f: f["pass_id"] == "preview" and f["final"], "preview DEM"),
    ("poses_complete", lambda f: f["quality"] == "refined", "refined poses"),
    (
        "pass_complete",
        lambda f: f["pass_id"] == "refined" and f.get("what") != "descent",
        "stereo refined pass",
    ),
    ("dem_update", lambda f: f["pass_id"] == "refined" and f["final"], "final DEM"),
    ("tiles_ready", lambda f: True, "tiles"),
    ("pass_complete", lambda f: f.get("what") == "descent", "descent"),
]
ALSO = "stereo preview pass"


def main(argv=None) -> int:
    node = Node("report", PARAMS, argv)
    until = UNTIL[node.params["until"]]
    needed = {until, ALSO}
    t0 = time.monotonic()
    stamps: dict[str, float] = {}
    progress = Progress(node.run_dir, node.name)
    order = [s for _, _, s in STAGES]

    def waiting() -> str:
        todo = [
            s
            for s in dict.fromkeys(order)
            if s not in stamps
            and (s in needed or order.index(s) < max(order.index(n) for n in needed))
        ]
        return "the stage(s) " + ", ".join(todo) + " (any event of the chain is progress)"

    progress.update(waiting())
    node.ready()
    for ev in node.events():
        if ev.kind != "input":
            continue
        for kind, test, stage in STAGES:
            if ev.msg.type == kind and stage not in stamps and test(ev.msg.fields):
                stamps[stage] = round(time.monotonic() - t0, 2)
                node.log.info("stage %-20s at %7.1f s", stage, stamps[stage])
        progress.update(waiting())
        if needed <= stamps.keys():
            break
    else:
        node.log.warning(
            "stopped before %s: reporting what the run has",
            ", ".join(sorted(needed - stamps.keys())),
        )
        # the launcher signals again and then kills after its stop_timeout: the figures of
        # a loaded machine may take longer, so first what matters (why, what failed), and
        # no second signal cuts the build short
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)
    stop = read_stop(node.run_dir) if not needed <= stamps.keys() else None
    extra = {"ended": stop["reason"]} if stop else None
    if extra:
        write_early(node.params["out"], stamps, extra)
    rep = build_report(node.params["out"], stamps, extra)
    for line in headline(rep):
        node.log.info("%s", line)
    node.log.info("report: %s/report.html", rep["out"])
    return 0 if needed <= stamps.keys() else 1


def write_early(out: str, stamps: dict, extra: dict) -> None:
    """``report.json`` with the timings, the reason the run ended and its failures, before
    the figures (``build_report`` replaces it)."""
    import json
    from pathlib import Path

    from nodes.lib.failures import read_failures
    from nodes.lib.run_folder import RunFolder
    from nodes.runtime.atomic import write_text

    path = RunFolder(out).report
    try:
        write_text(
            path,
            json.dumps(
                {
                    "out": str(Path(out).resolve()),
                    "timings_s": stamps,
                    **extra,
                    "failures": read_failures(out),
                    "partial": True,
                },
                indent=1,
            ),
        )
    except OSError:  # best effort on the way out (a full disk): build_report names the error
        pass


if __name__ == "__main__":
    sys.exit(main())
