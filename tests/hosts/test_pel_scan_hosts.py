"""``launch/pel_scan.toml scale=small`` across the two hosts of the rig: one stereo replica
here (A) and one, with the lander camera, on B (its tile set copied there by the launcher).
B's processes are killed mid-run, or (slow) its link cut for longer than the launcher and
the agent wait; each time the launcher starts B's nodes again when B answers, the pairs B
held are sent again, and the run completes with every depth map of every pass fused once and
the descent rendered on B."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from .launching import LaunchOnA, hosts_table

ROOT = Path(__file__).resolve().parents[2]
N_FRAMES = 4
ARGS = (
    "scale=small",
    f"n_frames={N_FRAMES}",
    "frame_size=256",
    "out=pel",  # relative: A's under the launcher's folder, B's under its checkout
    "replicas=1",
    "remote_stereo=true",
    "remote_host=b",
    "lander_host=b",
    "record=false",
    "nav_frames=0",  # the navigation check is test_pel_scan_lander.py's
    "--set",
    "stereo_scheduler.timeout_s=15",  # a pair held by a lost replica is sent again after this
)

pytestmark = pytest.mark.timeout(600)


HOST_TIMEOUT = 8.0  # s: the cut test's silence before each side gives the other up


def lab_file(two_hosts, folder: Path, host_timeout: float | None = None) -> Path:
    """pel_scan.toml with host B (its tiles synced there); ``host_timeout`` if given."""
    path = folder / "lab.toml"
    path.write_text(
        (f"host_timeout = {host_timeout}\n" if host_timeout else "")
        + hosts_table(two_hosts, sync=["${out}/tiles"])
        + f'[[include]]\nfile = "{ROOT / "launch" / "pel_scan.toml"}"\n'
    )
    return path


def fused_once(folder: Path) -> dict:
    """Per pass: the pair ids fusion fused (in order) against those the scheduler announced."""
    inputs = json.loads((folder / "pel" / "dem" / "pel_dem_inputs.json").read_text())["passes"]
    out = {}
    for pass_id, rec in inputs.items():
        announced = json.loads(
            (folder / "pel" / "depth" / pass_id / "pass_complete.json").read_text()
        )
        out[pass_id] = (rec["pair_ids"], announced["pair_ids"], rec["n_fused"], rec["n_expected"])
    return out


def check_completed(run: LaunchOnA, two_hosts, folder: Path) -> None:
    rc = run.wait(420)
    assert rc == 0, run.tail()
    passes = fused_once(folder)
    assert set(passes) == {"preview", "refined"}
    for pass_id, (fused, announced, n_fused, n_expected) in passes.items():
        assert len(fused) == len(set(fused)) == n_fused == n_expected, (pass_id, fused)
        assert sorted(fused) == sorted(announced), pass_id
    assert not (folder / "pel" / "failures").is_dir() or not any(
        json.loads(f.read_text()) for f in (folder / "pel" / "failures").glob("*.json")
    )
    # B's replica did share the work, and B rendered the descent into its own folder
    assert run.count("stereo_remote | INFO") >= 1, run.tail()
    # B's copy of the tiles, with A's time: whether a tile set is of this run is told on B
    # (a respawned lander camera catching up) by the launcher's clock
    index = Path("pel", "tiles", "index.json")
    assert (
        abs((two_hosts.checkout_b / index).stat().st_mtime - (folder / index).stat().st_mtime)
        < 1e-3
    )
    frames = sorted((two_hosts.checkout_b / "pel" / "descent").glob("0*.png"))
    assert len(frames) == N_FRAMES
    assert not (folder / "pel" / "descent").exists()
    rep = json.loads((folder / "pel" / "report.json").read_text())
    assert "descent" in rep["timings_s"]


def holding_a_pair(run: LaunchOnA, node: str) -> bool:
    """Whether ``node`` (its heartbeat, mirrored from B) has taken more pairs than it has
    answered: it is matching one."""
    from nodes.runtime import registry

    hb = registry.read_json(run.run_dir / "nodes" / f"{node}.json") or {}
    stats = {(t["topic"], t["direction"]): t for t in hb.get("topics", [])}
    taken = stats.get(("stereo/pairs", "in"), {}).get("received", 0)
    answered = stats.get(("stereo/depth", "out"), {}).get("sent", 0)
    return taken > answered


def kill_b(two_hosts) -> list[int]:
    pids = two_hosts.b_processes()
    for p in pids:
        try:
            os.kill(p, signal.SIGKILL)
        except ProcessLookupError:
            pass
    return pids


@pytest.fixture
def lab(two_hosts, tmp_path):
    import shutil

    shutil.rmtree(two_hosts.checkout_b / "pel", ignore_errors=True)  # an earlier test's
    return tmp_path


def test_b_killed_mid_run_the_run_completes_every_depth_map_fused_once(two_hosts, lab):
    folder = lab
    path = lab_file(two_hosts, folder)
    run = LaunchOnA(two_hosts, path, folder, *ARGS)
    try:
        # B has matched a pair of the refined pass: the scan is over, so B's nodes starting
        # again do not take the CPU the simulated drives' heartbeats need (on 2 loaded cores
        # a drive late by 0.7 s faults the beam)
        run.wait_for("stereo_remote | INFO refined", 300)
        # then, as far as its heartbeat (1 s old at most) tells, while it matches another: the
        # scheduler sends that one again after timeout_s (not asserted: the heartbeat can
        # be late, the pair answered already). Not longer than 2 s: on an idle machine the
        # rest of the run (refined pass, fusion, tiles, descent) takes about 15 s, and a B
        # killed after the run ended holds nothing to kill
        deadline = time.monotonic() + 2
        while time.monotonic() < deadline and not holding_a_pair(run, "stereo_remote"):
            time.sleep(0.05)
        killed = kill_b(two_hosts)
        assert len(killed) >= 3, run.tail()  # the agent, the replica, the lander camera
        run.wait_for("stereo_remote lost with host b", 30)
        run.wait_for("connecting to host b again", 60)
        check_completed(run, two_hosts, folder)  # none lost, none fused twice
        assert run.count("lander_camera ready") + run.count("lander_camera lost") >= 2
    finally:
        run.close()


@pytest.mark.slow
def test_b_cut_off_mid_run_the_run_completes_every_depth_map_fused_once(two_hosts, lab):
    folder = lab
    path = lab_file(two_hosts, folder, HOST_TIMEOUT)
    r = two_hosts.rig
    dev = f"rglb{r.ns_b.rsplit('-', 1)[1]}"
    run = LaunchOnA(two_hosts, path, folder, *ARGS)
    try:
        run.wait_for("stereo_remote | INFO refined", 300)  # after the scan, as above
        on_b = two_hosts.b_processes()
        subprocess.run(["ip", "-n", r.ns_b, "link", "set", dev, "down"], check=True)
        try:
            run.wait_for("stereo_remote lost with host b", HOST_TIMEOUT + 10)
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and set(on_b) & set(two_hosts.b_processes()):
                time.sleep(0.2)
            assert not set(on_b) & set(two_hosts.b_processes())  # B stopped its own
        finally:
            subprocess.run(["ip", "-n", r.ns_b, "link", "set", dev, "up"], check=True)
        check_completed(run, two_hosts, folder)
    finally:
        run.close()
