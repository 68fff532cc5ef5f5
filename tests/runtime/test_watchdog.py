"""The progress watchdog and deliberate ends of a run, through the launcher with real processes."""

import time

import pytest
from rt_helpers import alive, launch, node_pids

from nodes.runtime import watchdog
from nodes.runtime.launch import LaunchError, load

STALLING = """
stall_timeout = {timeout}
[[node]]
name = "idle"
module = "rl_listener"
params = {{tick = 0.1}}
[[node]]
name = "staller"
module = "rl_staller"
params = {{waiting_for = "the frames of station 3", progress_s = {progress_s}}}
"""


def test_a_node_without_progress_ends_the_run_naming_what_it_waits_for(tmp_path):
    t0 = time.monotonic()
    rc, out = launch(STALLING.format(timeout=2, progress_s=4), tmp_path, timeout=90)
    took = time.monotonic() - t0
    assert rc == 1, out
    line = [ln for ln in out.splitlines() if "launch | ERROR stalled:" in ln]
    assert line, out
    assert "staller has made no progress for" in line[0] and "(stall_timeout 2 s)" in line[0]
    assert "waiting for the frames of station 3" in line[0]
    assert "idle" not in line[0]  # no work, no stall
    # it made progress for 4 s, longer than the timeout: not stalled before it stopped
    assert took > 4 + 2, out
    for name, pid in node_pids(tmp_path / "run").items():
        assert not alive(pid), f"{name} (pid {pid}) still alive"


def test_without_stall_timeout_nobody_is_stopped(tmp_path):
    p = launch(STALLING.format(timeout=0, progress_s=0.2), tmp_path, wait=False)
    time.sleep(6)
    assert p.poll() is None
    p.terminate()
    out, _ = p.communicate(timeout=60)
    assert "stalled" not in out, out


def test_a_node_ending_the_run_is_not_respawned_and_named(tmp_path):
    toml = """
[[node]]
name = "staller"
module = "rl_staller"
respawn = true
params = {waiting_for = "x", progress_s = 0.5, end_reason = "3 of 4 items failed"}
[[node]]
name = "idle"
module = "rl_listener"
params = {tick = 0.1}
"""
    rc, out = launch(toml, tmp_path, timeout=90)
    assert rc == 1, out
    assert "launch | ERROR staller ended the run: 3 of 4 items failed" in out
    assert "respawning staller" not in out
    assert (
        watchdog.read_stop(tmp_path / "run")["reason"]
        == "staller ended the run: 3 of 4 items failed"
    )


@pytest.mark.parametrize("value", ['"soon"', "-1", "true"])
def test_a_bad_stall_timeout_is_refused_naming_the_key(tmp_path, value):
    f = tmp_path / "bad.toml"
    f.write_text(f'stall_timeout = {value}\n[[node]]\nname = "a"\nmodule = "rl_listener"\n')
    with pytest.raises(LaunchError, match="stall_timeout must be a number of seconds >= 0"):
        load(f)


def test_stalled_picks_the_longest_wait_of_live_nodes_only(tmp_path):
    a = watchdog.Progress(tmp_path, "a", min_period_s=0)
    b = watchdog.Progress(tmp_path, "b", min_period_s=0)
    a.update("maps")
    b.update("")  # idle
    import os

    now = time.time() + 100
    c = watchdog.Progress(tmp_path, "c", min_period_s=0)
    c.update("frames")
    c.time -= 20
    c.waiting("frames of station 3")  # no progress: the time stays
    pids = {"a": os.getpid(), "b": os.getpid(), "c": os.getpid()}
    assert [(n, w) for n, _, w in watchdog.stalled(tmp_path, 50, pids, now)] == [
        ("c", "frames of station 3"),
        ("a", "maps"),
    ]
    assert watchdog.stalled(tmp_path, 150, pids, now) == []
    assert watchdog.stalled(tmp_path, 50, {"a": os.getpid() + 1}, now) == []  # another process


def test_waiting_counts_from_since_at_the_earliest(tmp_path):
    import os

    a = watchdog.Progress(tmp_path, "a", min_period_s=0)
    a.update("tiles")
    now = time.time() + 100
    assert watchdog.stalled(tmp_path, 50, {"a": os.getpid()}, now)
    assert watchdog.stalled(tmp_path, 50, {"a": os.getpid()}, now, since=now - 10) == []
