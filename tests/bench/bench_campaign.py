"""Benchmark of a campaign (issue #19): ``regolab campaign`` over the terrain models on this
host alone, then with one of the stereo replicas on a second host (the two-host rig of
tests/hosts: network namespaces, a veth pair, an sshd in B; needs root).

    .venv/bin/python tests/bench/bench_campaign.py [--models 1,2,3,4,5] [--scale small]

Both campaigns have the same number of replicas (two here; one here and one on B) and the
lander camera here. Prints each campaign's table, its wall time against its models' own wall
times added up (overlapping runs share the cores, so that sum is no serial run), and the
ratio of the two campaigns' wall times, with the load average. On this one
machine the second "host" shares its cores: the figure shows what the hosts' machinery
costs, not what a second machine would add.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from tests.hosts import rig as rigmod  # noqa: E402
from tests.hosts.conftest import TwoHosts, _checkout_for_b  # noqa: E402
from tests.hosts.launching import REGOLAB, hosts_table  # noqa: E402


def campaign(rig: rigmod.Rig, folder: Path, launch: Path, models: str, args: dict) -> dict:
    path = folder / "campaign.toml"
    lines = [f'launch = "{launch}"', f"models = [{models}]", f'out = "{folder / "out"}"', "[args]"]
    lines += [f"{k} = {json.dumps(v)}" for k, v in args.items()]
    path.write_text("\n".join(lines) + "\n")
    t0 = time.monotonic()
    with open(folder / "campaign.log", "w") as log:
        rc = subprocess.run(
            rig.in_a([REGOLAB, "campaign", str(path)]), cwd=folder, stdout=log, stderr=log
        ).returncode
    summary = json.loads((folder / "out" / "campaign.json").read_text())
    summary.update(rc=rc, measured_s=time.monotonic() - t0)
    table = (folder / "campaign.log").read_text().splitlines()
    start = next(i for i, line in enumerate(table) if line.split()[:2] == ["model", "status"])
    summary["table"] = "\n".join(table[start:])
    return summary


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--models", default="1,2,3,4,5")
    ap.add_argument("--scale", default="small")
    a = ap.parse_args()
    reason = rigmod.why_not()
    if reason:
        print(f"bench_campaign: skipped: two-host rig: {reason}")
        return 0
    base = Path(tempfile.mkdtemp(prefix="bench_campaign-"))
    tmp_b = base / "tmp_b"
    (tmp_b / "run").mkdir(parents=True, mode=0o700)
    two = TwoHosts(
        rigmod.start(base / "rig", {"TMPDIR": str(tmp_b), "XDG_RUNTIME_DIR": str(tmp_b / "run")}),
        _checkout_for_b(base / "checkout_b"),
        tmp_b,
    )
    common = {"scale": a.scale, "record": False}
    try:
        one = base / "one_host"
        one.mkdir()
        print(f"load before: {os.getloadavg()[0]:.1f}", flush=True)
        alone = campaign(
            two.rig, one, ROOT / "launch" / "pel_scan.toml", a.models, {**common, "replicas": 2}
        )
        lab = base / "two_hosts"
        lab.mkdir()
        (lab / "lab.toml").write_text(
            hosts_table(two) + f'[[include]]\nfile = "{ROOT / "launch" / "pel_scan.toml"}"\n'
        )
        print(f"load between: {os.getloadavg()[0]:.1f}", flush=True)
        spread = campaign(
            two.rig,
            lab,
            lab / "lab.toml",
            a.models,
            {**common, "replicas": 1, "remote_stereo": True, "remote_host": "b"},
        )
        print(f"load after: {os.getloadavg()[0]:.1f}")
    finally:
        two.rig.close()
    for name, s in (("this host alone, 2 replicas", alone), ("1 replica here, 1 on B", spread)):
        print(f"\n== {name}: status {s['rc']}")
        print(s["table"])
    print(f"\n{'campaign':<30} {'wall s':>7} {'models added s':>16} {'ratio':>12}")
    for name, s in (("this host alone", alone), ("one replica on B", spread)):
        print(
            f"{name:<30} {s['wall_s']:>7.0f} {s['sum_of_runs_s']:>16.0f} "
            f"{s['sum_of_runs_s'] / s['wall_s']:>12.2f}"
        )
    print(f"ratio, with B / alone: {spread['wall_s'] / alone['wall_s']:.2f}")
    return 0 if alone["rc"] == spread["rc"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
