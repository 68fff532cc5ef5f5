"""Motion soak: every fault scenario of ``tests/motion/scenarios.py`` run many times while a
CPU burner keeps both cores busy at normal priority (``make soak``; not part of ``make test``).

Prints one row per scenario: runs, detected, detection time p50 / p99 / max (from the
injection request to the ``motion_fault`` message at a subscriber), resumed at the right
station, failures; then the target check (0 failures, detection p99 within
heartbeat_timeout + 150 ms) and the simulator's own lateness (late heartbeats of the
simulated drives, which would make a failure the simulator's, not the master's).

    python tests/soak/soak_motion.py [--runs 50] [--burners 2] [--only NAME ...]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from tests.motion.scenarios import HEARTBEAT_TIMEOUT, SCENARIOS, Rig, run_scenario  # noqa: E402

TARGET_S = HEARTBEAT_TIMEOUT + 0.150
SIM_DEADLINE_MS = (HEARTBEAT_TIMEOUT - 0.100) * 1000  # a heartbeat later than this is a loss
MASTER_DEADLINE_MS = (0.5 - 0.100) * 1000  # the drives' master_heartbeat_timeout


def burn() -> None:
    x = 0
    while True:
        for i in range(100000):
            x += i * i


def pct(values, q):
    if not values:
        return float("nan")
    s = sorted(values)
    return s[min(len(s) - 1, int(round(q * (len(s) - 1))))]


def soak(name: str, runs: int, tmp: Path, log) -> dict:
    rig = Rig(tmp / name.replace(" ", "_").replace(",", ""))
    outcomes = []
    try:
        rig.start()
        if name != "fault during homing":
            rig.begin()
        for i in range(runs):
            out = run_scenario(rig, name)
            outcomes.append(out)
            mark = "ok" if not out.error else "FAIL " + out.error.splitlines()[0][:150]
            detection = "" if out.detection_s is None else f"{out.detection_s * 1000:.0f} ms"
            sim_late = (
                f" [simulator late x{out.sim_late}, max {out.sim_max_late_ms:.0f} ms]"
                if out.sim_late
                else ""
            )
            master_late = (
                f" [master late x{out.master_late}, heartbeat max {out.master_max_late_ms:.0f} ms]"
                if out.master_late
                else ""
            )
            notes = " ".join(out.notes)
            log(f"  {name} #{i + 1}: {mark} {detection} {notes}{sim_late}{master_late}")
            if out.error:
                # a failed run leaves the rig in an unknown state: start a fresh one
                rig.close()
                for attempt in range(3):
                    rig = Rig(tmp / f"{name.replace(' ', '_').replace(',', '')}_{i}_{attempt}")
                    try:
                        rig.start()
                        if name != "fault during homing":
                            rig.begin()
                        break
                    except Exception as e:
                        log(f"  {name}: a fresh rig did not start: {str(e).splitlines()[-1][:200]}")
                        rig.close()
                else:
                    raise RuntimeError(f"{name}: no rig would start")
    finally:
        rig.close()
    det = [o.detection_s for o in outcomes if o.detection_s is not None]
    return {
        "scenario": name,
        "runs": len(outcomes),
        "detected": sum(o.detected for o in outcomes),
        "p50": pct(det, 0.5),
        "p99": pct(det, 0.99),
        "max": max(det) if det else float("nan"),
        "resumed": sum(o.resumed for o in outcomes),
        "failures": sum(bool(o.error) for o in outcomes),
        "errors": [o.error for o in outcomes if o.error][:3],
        # a failed run in which a simulated drive sent a heartbeat later than the master may
        # wait (heartbeat_timeout - one period): the simulator's fault, not the master's
        "failed_sim_late": sum(
            bool(o.error) and o.sim_max_late_ms >= SIM_DEADLINE_MS for o in outcomes
        ),
        # ... or the master sent its own so late that the drives stopped themselves
        "failed_master_late": sum(
            bool(o.error)
            and o.sim_max_late_ms < SIM_DEADLINE_MS
            and o.master_max_late_ms >= MASTER_DEADLINE_MS
            for o in outcomes
        ),
        "runs_sim_late": sum(o.sim_late > 0 for o in outcomes),
        "runs_master_late": sum(o.master_late > 0 for o in outcomes),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--burners", type=int, default=2, help="busy processes at normal priority")
    ap.add_argument("--only", nargs="*", default=None, help="scenario names (default: all)")
    ap.add_argument("--json", default="", help="also write the rows to this file")
    args = ap.parse_args(argv)
    names = args.only or list(SCENARIOS)
    for n in names:
        if n not in SCENARIOS:
            ap.error(f"unknown scenario {n!r}; one of {list(SCENARIOS)}")
    burners = [mp.Process(target=burn, daemon=True) for _ in range(args.burners)]
    for b in burners:
        b.start()
    t_start = time.time()
    tmp = Path(tempfile.mkdtemp(prefix="soak_motion_"))
    rows = []
    try:
        for n in names:
            print(f"== {n}: {args.runs} runs", flush=True)
            r = soak(n, args.runs, tmp, lambda s: print(s, flush=True))
            rows.append(r)
            print(
                f"   {n}: {r['runs']} runs, {r['detected']} detected, {r['p50'] * 1000:.0f} / "
                f"{r['p99'] * 1000:.0f} / {r['max'] * 1000:.0f} ms, {r['resumed']} resumed, "
                f"{r['failures']} failures ({r['failed_sim_late']} with the simulator late, "
                f"{r['failed_master_late']} with the master late)",
                flush=True,
            )
    finally:
        for b in burners:
            b.terminate()
    print()
    print(
        f"motion soak {time.strftime('%Y-%m-%d', time.gmtime(t_start))}, "
        f"{args.burners} CPU burners, "
        f"heartbeat_timeout {HEARTBEAT_TIMEOUT} s, {time.time() - t_start:.0f} s"
    )
    print(
        "| scenario | runs | detected | detection p50 / p99 / max (ms) | resumed | failures "
        "| of them: a simulated drive / the master missed its heartbeat deadline |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(
            f"| {r['scenario']} | {r['runs']} | {r['detected']} | {r['p50'] * 1000:.0f} / "
            f"{r['p99'] * 1000:.0f} / {r['max'] * 1000:.0f} | {r['resumed']} | {r['failures']} "
            f"| {r['failed_sim_late']} / {r['failed_master_late']} |"
        )
    worst = max((r["p99"] for r in rows), default=0.0)
    fails = sum(r["failures"] for r in rows)
    print(
        f"\nfailures {fails} (target 0); worst detection p99 {worst * 1000:.0f} ms "
        f"(target <= {TARGET_S * 1000:.0f} ms): "
        f"{'reached' if fails == 0 and worst <= TARGET_S else 'NOT reached'}"
    )
    print(
        "runs in which the simulated drives sent a heartbeat late / the master lost a SYNC slot or "
        "sent its heartbeat late: "
        + ", ".join(f"{r['scenario']} {r['runs_sim_late']} / {r['runs_master_late']}" for r in rows)
    )
    for r in rows:
        for e in r["errors"]:
            print(f"  {r['scenario']}: {e[:300]}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0 if fails == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
