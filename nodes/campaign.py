"""``regolab campaign [CAMPAIGN.toml] [name=value ...]``: one launch file run for several
terrain models, one after another on the one beam, the acquisition of each model overlapping
the processing of the one before; a table of every model's figures at the end.

Campaign file (TOML; ``launch/campaign.toml``)::

    launch = "pel_scan.toml"   # relative to this file (a lab file with [hosts] works alike)
    models = [1, 2, 3, 4, 5]
    out = "out/campaign"       # each model's run folder: <out>/model<N>
    can_port = 18900           # model N's CAN hub on can_port + N (runs overlap)
    [args]                     # the launch file's arguments, for every model
    scale = "small"

``name=value`` on the command line sets a campaign key (``models=[3, 4]``, ``out=...``) or,
else, a launch argument. A model's launch starts when the one before has finished its scan
(its report node logs ``stage scan done``) or has ended; the campaign's status is the first
non-zero status of its launches. ``<out>/campaign.json`` holds the table's figures.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from nodes.runtime.atomic import write_text
from nodes.runtime.launch import read_toml

SCAN_DONE = "stage scan done"  # the report node's line when the beam is free again
KEYS = {"launch", "models", "out", "can_port", "args"}


class CampaignError(ValueError):
    """A campaign file or override is wrong; the text names the file and the key."""


@dataclass
class Campaign:
    path: Path
    launch: Path
    models: list[int]
    out: Path
    can_port: int
    args: dict = field(default_factory=dict)


def _toml_value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def load(path: str | Path, overrides: list[str] | None = None) -> Campaign:
    """Read and check a campaign file with ``name=value`` overrides."""
    path = Path(path)
    f = str(path)
    data = read_toml(path, CampaignError)
    bad = set(data) - KEYS
    if bad:
        raise CampaignError(f"{f}: unknown key(s) {sorted(bad)} (known: {sorted(KEYS)})")
    args = dict(data.get("args", {}))
    for item in overrides or []:
        name, sep, text = item.partition("=")
        if not sep or not name:
            raise CampaignError(f"{f}: override {item!r} must be name=value")
        if name in KEYS - {"args"}:
            data[name] = _toml_value(text)
        else:
            args[name] = text  # the launcher types it against the launch file's default
    launch = path.parent / str(data.get("launch", ""))
    if not data.get("launch") or not launch.is_file():
        raise CampaignError(f"{f}: launch must name a launch file (relative to this one)")
    models = data.get("models")
    if not (isinstance(models, list) and models and all(isinstance(m, int) for m in models)):
        raise CampaignError(f"{f}: models must be a non-empty list of model numbers")
    port = data.get("can_port", 18900)
    if not isinstance(port, int) or not 1024 <= port <= 65000:
        raise CampaignError(f"{f}: can_port must be a port number (1024..65000)")
    if "model" in args or "out" in args or "can_port" in args:
        raise CampaignError(f"{f}: model, out and can_port are the campaign's, not args")
    out = Path(str(data.get("out", "out/campaign")))
    return Campaign(path, launch, list(models), out, port, args)


class _Run:
    """One model's ``regolab launch``; its output prefixed with the model and kept."""

    def __init__(self, c: Campaign, model: int, out=sys.stdout):
        self.model = model
        self.folder = c.out / f"model{model}"
        self.scan_done = threading.Event()
        self.started = time.monotonic()
        self.ended: float | None = None
        argv = [sys.executable, "-m", "nodes.cli", "launch", str(c.launch)]
        argv += [f"model={model}", f"out={self.folder}", f"can_port={c.can_port + model}"]
        argv += [f"{k}={_text(v)}" for k, v in c.args.items()]
        self.proc = subprocess.Popen(
            argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1
        )
        self._out = out
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            if SCAN_DONE in line:
                self.scan_done.set()
            try:
                self._out.write(f"m{self.model} {line}")
                self._out.flush()
            except (OSError, ValueError):
                pass
        self.scan_done.set()  # ended: the beam is free either way

    def wait(self) -> int:
        rc = self.proc.wait()
        self._thread.join(5)
        self.ended = time.monotonic()
        return rc


def _text(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, dict)):
        return json.dumps(v)
    return str(v)


def figures(folder: Path) -> dict:
    """A model's row: its report.json's timings and final DEM, and the pairs fused."""
    row: dict[str, Any] = {}
    try:
        rep = json.loads((folder / "report.json").read_text())
    except (OSError, ValueError):
        return row
    t = rep.get("timings_s", {})
    row["scan_s"] = _span(t, "scan started", "scan done")
    row["processing_s"] = _span(t, "scan done", "descent")
    dem = rep.get("dem", {}).get("pel_dem", {})
    if dem:
        row["rmse_plane_mm"] = 1000 * dem["rmse_plane"]
        row["coverage"] = dem["coverage"]
    try:
        inputs = json.loads((folder / "dem" / "pel_dem_inputs.json").read_text())["passes"]
        row["pairs_fused"] = sum(p["n_fused"] for p in inputs.values())
    except (OSError, ValueError, KeyError):
        pass
    return row


def _span(t: dict, a: str, b: str) -> float | None:
    return t[b] - t[a] if a in t and b in t else None


def table(rows: list[dict]) -> str:
    def num(v, fmt):
        return "-" if v is None else format(v, fmt)

    lines = [
        f"{'model':>5} {'status':>6} {'wall s':>7} {'scan s':>7} {'proc s':>7} "
        f"{'RMSE mm':>8} {'cover %':>8} {'pairs':>6}"
    ]
    for r in rows:
        lines.append(
            f"{r['model']:>5} {r['status']:>6} {num(r.get('wall_s'), '.0f'):>7} "
            f"{num(r.get('scan_s'), '.0f'):>7} {num(r.get('processing_s'), '.0f'):>7} "
            f"{num(r.get('rmse_plane_mm'), '.2f'):>8} "
            f"{num(None if r.get('coverage') is None else 100 * r['coverage'], '.1f'):>8} "
            f"{num(r.get('pairs_fused'), 'd'):>6}"
        )
    return "\n".join(lines)


def run(c: Campaign, out=sys.stdout) -> int:
    """Run the campaign; returns the first non-zero launch status, else 0."""
    c.out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    runs: list[_Run] = []
    try:
        for model in c.models:
            if runs:
                runs[-1].scan_done.wait()  # one scan at a time: the beam
            runs.append(_Run(c, model, out))
        statuses = [r.wait() for r in runs]
    except KeyboardInterrupt:
        for r in runs:
            if r.proc.poll() is None:
                r.proc.send_signal(2)  # each launcher stops its own nodes in order
        statuses = [r.wait() for r in runs]
    wall = time.monotonic() - t0
    rows = []
    for r, rc in zip(runs, statuses, strict=True):
        rows.append(
            {
                "model": r.model,
                "status": rc,
                "start_s": r.started - t0,
                "end_s": (r.ended or time.monotonic()) - t0,
                "wall_s": (r.ended or time.monotonic()) - r.started,
                **figures(r.folder),
            }
        )
    # each model's own wall time added up: what the runs took, slowed by sharing the cores
    added = sum(r["wall_s"] for r in rows)
    summary = {"models": rows, "wall_s": wall, "sum_of_runs_s": added}
    write_text(c.out / "campaign.json", json.dumps(summary, indent=1))
    print(table(rows), file=out)
    print(
        f"campaign: {len(rows)} model(s) in {wall:.0f} s "
        f"(each model's own wall time, added up: {added:.0f} s)",
        file=out,
    )
    return next((rc for rc in statuses if rc != 0), 0)


def main(argv: list[str]) -> int:
    import argparse

    ap = argparse.ArgumentParser(
        prog="regolab campaign",
        description="a launch file over several terrain models, acquisitions overlapping",
    )
    ap.add_argument("file", nargs="?", default="launch/campaign.toml")
    ap.add_argument("overrides", nargs="*", metavar="name=value")
    ap.add_argument("--check", action="store_true", help="only check each model's launch")
    a = ap.parse_intermixed_args(argv)
    if "=" in a.file:  # only overrides given: the default campaign file
        a.overrides.insert(0, a.file)
        a.file = "launch/campaign.toml"
    try:
        c = load(a.file, a.overrides)
    except CampaignError as e:
        print(f"regolab campaign: {e}", file=sys.stderr)
        return 2
    if a.check:
        return check(c)
    return run(c)


def check(c: Campaign) -> int:
    """Each model's launch checked as ``regolab launch --check`` would (0: all good)."""
    from nodes.runtime.launch import LaunchError
    from nodes.runtime.launch import load as load_launch

    for model in c.models:
        args = [
            f"model={model}",
            f"out={c.out / f'model{model}'}",
            f"can_port={c.can_port + model}",
        ]
        try:
            load_launch(c.launch, args + [f"{k}={_text(v)}" for k, v in c.args.items()])
        except LaunchError as e:
            print(f"regolab campaign: model {model}: {e}", file=sys.stderr)
            return 2
        print(f"model {model}: {c.launch} checked")
    return 0
