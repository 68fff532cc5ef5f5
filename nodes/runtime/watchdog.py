"""Progress and deliberate ends of a run, shared by the nodes and the launcher through the run dir.

A node that has work to finish says what it waits for and when it last got on with it;
the launcher ends a run in which some node has waited ``stall_timeout`` seconds without
progress (launch file: top-level ``stall_timeout``, 0 = off)::

    progress/<node>.json    {"node", "pid", "waiting_for", "time"}   (Progress)
    ended/<node>.json       {"node", "pid", "reason", "time"}        (end_run)
    stop.json               {"reason", "status", "time"}             (the launcher, when it stops)

``end_run`` is how a stage ends the whole run on purpose (say, more than its
``max_failed_fraction`` of items failed): the node writes the reason and exits 1, and the
launcher stops the run with exit 1 and that reason, whether or not the node is ``required``
or would be respawned.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from . import registry

PROGRESS_DIR, ENDED_DIR, STOP_FILE = "progress", "ended", "stop.json"


class Progress:
    """What one node still waits for, written to ``progress/<node>.json`` in the run dir.

    ``update(waiting_for)`` records progress now and what is still pending (``""``: nothing,
    the node is idle and cannot stall). ``waiting(waiting_for)`` only changes the text, keeping
    the time of the last progress. Writes are throttled to one per ``min_period_s`` unless
    the text changes between pending and idle."""

    def __init__(self, run_dir: str | os.PathLike, node: str, min_period_s: float = 0.5):
        self.path = Path(run_dir) / PROGRESS_DIR / f"{registry.escape(node)}.json"
        self.node = node
        self.min_period_s = min_period_s
        self.waiting_for = ""
        self.time = time.time()
        self._written = 0.0
        self._written_busy = False

    def update(self, waiting_for: str = "") -> None:
        self.time = time.time()
        self._set(waiting_for)

    def waiting(self, waiting_for: str) -> None:
        self._set(waiting_for)

    def _set(self, waiting_for: str) -> None:
        self.waiting_for = waiting_for
        busy = bool(waiting_for)
        now = time.monotonic()
        if busy == self._written_busy and now - self._written < self.min_period_s:
            return
        self._written, self._written_busy = now, busy
        try:
            registry.write_json(
                self.path,
                {
                    "node": self.node,
                    "pid": os.getpid(),
                    "waiting_for": waiting_for,
                    "time": self.time,
                },
            )
        except OSError:
            pass  # a full disk must not stop the work; the watchdog then sees no news


def end_run(run_dir: str | os.PathLike, node: str, reason: str) -> None:
    """Record that ``node`` (this process) ends the run because of ``reason``; the caller
    then exits with status 1."""
    registry.write_json(
        Path(run_dir) / ENDED_DIR / f"{registry.escape(node)}.json",
        {"node": node, "pid": os.getpid(), "reason": reason, "time": time.time()},
    )


def ended(run_dir: str | os.PathLike, node: str, pid: int) -> str | None:
    """The reason ``node`` (process ``pid``) gave for ending the run, or None."""
    d = registry.read_json(Path(run_dir) / ENDED_DIR / f"{registry.escape(node)}.json")
    if d and d.get("pid") == pid:
        return str(d.get("reason", ""))
    return None


def stalled(
    run_dir: str | os.PathLike,
    timeout_s: float,
    pids: dict[str, int],
    now: float | None = None,
    since: float = 0.0,
) -> list[tuple[str, float, str]]:
    """(node, seconds without progress, what it waits for) of each node among ``pids``
    (name -> live pid) that has waited more than ``timeout_s``, the longest first; waiting
    counts from ``since`` (epoch s) at the earliest."""
    now = time.time() if now is None else now
    out = []
    for name, pid in pids.items():
        d = registry.read_json(Path(run_dir) / PROGRESS_DIR / f"{registry.escape(name)}.json")
        if not d or d.get("pid") != pid or not d.get("waiting_for"):
            continue
        idle = now - max(float(d.get("time", now)), since)
        if idle > timeout_s:
            out.append((name, idle, str(d["waiting_for"])))
    return sorted(out, key=lambda t: -t[1])


def write_stop(run_dir: str | os.PathLike, reason: str, status: int) -> None:
    registry.write_json(
        Path(run_dir) / STOP_FILE, {"reason": reason, "status": status, "time": time.time()}
    )


def read_stop(run_dir: str | os.PathLike) -> dict | None:
    """Why the launcher is stopping the run (``reason``, ``status``), if it is."""
    return registry.read_json(Path(run_dir) / STOP_FILE)
