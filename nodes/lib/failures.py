"""Work a stage gave up on, and the rule that decides whether the run goes on without it.

Every stage of the chain that skips an item it cannot do (a stereo pair, a frame, a depth
map) records it in ``<out>/failures/<stage>.json`` (``FailureLog``; written under a
temporary name and renamed)::

    {"stage": "stereo", "failures": [{"stage", "pass_id", "item", "reason", "attempts"}, ...]}

The report lists them all (``read_failures``). The rule (``too_many``): a stage goes on
without its failed items while they are at most ``max_failed_fraction`` of the items of a
pass (a batch of work that completes together); above that, it ends the run with exit 1 and
a line naming the stage, the count and the first failures (``summary``).
"""

from __future__ import annotations

import json
import os

from nodes.lib.run_folder import RunFolder
from nodes.runtime.atomic import write_text


def too_many(n_failed: int, n_items: int, max_failed_fraction: float) -> bool:
    """True when ``n_failed`` of ``n_items`` is more than the allowed fraction (0 allows none,
    1 allows all)."""
    return n_items > 0 and n_failed > max_failed_fraction * n_items


def summary(
    stage: str,
    pass_id: str,
    failures: list[dict],
    n_items: int,
    max_failed_fraction: float,
    show: int = 3,
    n_failed: int | None = None,
) -> str:
    """One line: ``stereo pass preview: 14 of 14 failed (max_failed_fraction 0.25): cam0/0-1:
    <reason>; ...`` (``n_failed``: the count, when not every failure has a record)."""
    n = len(failures) if n_failed is None else n_failed
    shown = "; ".join(f"{f['item']}: {f['reason']}" for f in failures[:show])
    more = f"; and {len(failures) - show} more" if len(failures) > show else ""
    return (
        f"{stage} pass {pass_id}: {n} of {n_items} failed (max_failed_fraction "
        f"{max_failed_fraction:g}): {shown}{more}"
    )


class FailureLog:
    """The failures of one stage in a run; each ``add`` rewrites ``<out>/failures/<stage>.json``
    (no file without failures). An item failed again replaces its earlier record. With
    ``out`` empty it only keeps them in memory."""

    def __init__(self, out: str | os.PathLike, stage: str):
        self.stage = stage
        self.path = RunFolder(out).failures / f"{stage}.json" if out else None
        self.items: dict[tuple[str, str], dict] = {}

    def add(self, pass_id: str, item: str, reason: str, attempts: int = 1) -> dict:
        rec = {
            "stage": self.stage,
            "pass_id": str(pass_id),
            "item": str(item),
            "reason": str(reason),
            "attempts": int(attempts),
        }
        self.items[(str(pass_id), str(item))] = rec
        self._write()
        return rec

    def remove(self, pass_id: str, item: str) -> None:
        """An item that failed and then came through after all (a late answer)."""
        if self.items.pop((str(pass_id), str(item)), None) is not None:
            self._write()

    def of_pass(self, pass_id: str) -> list[dict]:
        return [r for (p, _), r in self.items.items() if p == pass_id]

    def _write(self) -> None:
        if self.path is None:
            return
        body = json.dumps({"stage": self.stage, "failures": list(self.items.values())}, indent=1)
        try:
            write_text(self.path, body)
        except OSError as e:
            raise OSError(e.errno, f"could not write {self.path}: {e.strerror or e}") from e


def read_failures(out: str | os.PathLike) -> list[dict]:
    """Every failure recorded in ``<out>/failures/``, by stage file name; an unreadable file
    is itself listed as a failure of its stage."""
    d = RunFolder(out).failures
    recs: list[dict] = []
    for p in sorted(d.glob("*.json")) if d.is_dir() else []:
        try:
            recs += list(json.loads(p.read_text())["failures"])
        except (OSError, ValueError, KeyError, TypeError) as e:
            recs.append(
                {
                    "stage": p.stem,
                    "pass_id": "",
                    "item": str(p),
                    "reason": f"failure list unreadable: {e}",
                    "attempts": 0,
                }
            )
    return recs
