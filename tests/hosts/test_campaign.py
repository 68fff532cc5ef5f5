"""``regolab campaign`` on a launch file whose one node stands for a model's run: it says
"stage scan done" as the report node does, writes its report.json and goes on processing.
Each model's launch starts when the one before has finished its scan (never two scans at
once), so it overlaps the processing of the one before; the table and campaign.json have
every model's figures, and a failed model's status is the campaign's."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REGOLAB = str(Path(sys.executable).with_name("regolab"))
MODEL_RUN = """
import json, pathlib, sys, time
out, model = pathlib.Path(sys.argv[1]), int(sys.argv[2])
time.sleep(0.5)  # the scan
print("INFO stage scan done at 0.5 s", flush=True)
out.mkdir(parents=True, exist_ok=True)
time.sleep(1.5)  # the processing
rep = {"timings_s": {"scan started": 0.0, "scan done": 1.0, "descent": 3.5},
       "dem": {"pel_dem": {"rmse_plane": 0.001 * model, "coverage": 1.0}}}
(out / "report.json").write_text(json.dumps(rep))
sys.exit(3 if model == int(sys.argv[3]) else 0)
"""

pytestmark = pytest.mark.timeout(120)


def campaign_files(tmp_path: Path, fail_model: int = 0) -> Path:
    (tmp_path / "model.toml").write_text(
        f"""
[args]
model = 1
out = "x"
can_port = 1
fail = {fail_model}
[[node]]
name = "report"
required = true
command = ["python", "-c", {json.dumps(MODEL_RUN)}, "${{out}}", "${{model}}", "${{fail}}"]
"""
    )
    path = tmp_path / "campaign.toml"
    path.write_text(
        f'launch = "model.toml"\nmodels = [1, 2, 3]\nout = "{tmp_path / "out"}"\n'
        f"[args]\nfail = {fail_model}\n"
    )
    return path


def test_each_scan_waits_for_the_one_before_and_overlaps_its_processing(tmp_path):
    res = subprocess.run(
        [REGOLAB, "campaign", str(campaign_files(tmp_path))],
        capture_output=True,
        text=True,
        timeout=100,
    )
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr
    summary = json.loads((tmp_path / "out" / "campaign.json").read_text())
    rows = summary["models"]
    assert [r["model"] for r in rows] == [1, 2, 3] and all(r["status"] == 0 for r in rows)
    for before, after in zip(rows, rows[1:], strict=False):
        # started after the scan before it (0.5 s in), during that one's processing
        assert before["start_s"] + 0.5 <= after["start_s"] < before["end_s"], (before, after)
    assert summary["wall_s"] < summary["sum_of_runs_s"]
    assert [round(r["rmse_plane_mm"], 6) for r in rows] == [1.0, 2.0, 3.0]
    lines = res.stdout.splitlines()
    header = next(i for i, line in enumerate(lines) if line.split()[:2] == ["model", "status"])
    assert [line.split()[0] for line in lines[header + 1 : header + 4]] == ["1", "2", "3"]


def test_a_failed_model_fails_the_campaign_and_the_others_still_run(tmp_path):
    res = subprocess.run(
        [REGOLAB, "campaign", str(campaign_files(tmp_path, fail_model=2)), "models=[1, 2, 3]"],
        capture_output=True,
        text=True,
        timeout=100,
    )
    rows = json.loads((tmp_path / "out" / "campaign.json").read_text())["models"]
    assert [r["status"] for r in rows] == [0, 3, 0]
    assert res.returncode == 3, res.stdout[-2000:]


def test_the_shipped_campaign_checks_and_a_bad_one_is_named(capsys):
    from nodes import campaign

    root = Path(__file__).resolve().parents[2]
    c = campaign.load(root / "launch" / "campaign.toml")
    assert c.models == [1, 2, 3, 4, 5]
    assert campaign.check(c) == 0
    out = capsys.readouterr().out
    assert [line.split()[1] for line in out.splitlines()] == ["1:", "2:", "3:", "4:", "5:"]
    bad = campaign.load(root / "launch" / "campaign.toml", ["models=[9]"])
    assert campaign.check(bad) == 2
    assert "model 9:" in capsys.readouterr().err
