"""The agent on host B (``nodes.runtime.agent``) stops every process it started when the
launcher's side goes away: the launcher killed with SIGKILL, or the connection cut without a
word (the veth link down), each within the stop timeout (after the silence, for a cut)."""

from __future__ import annotations

import json
import signal
import subprocess
import threading
import time

import psutil
import pytest

STOP_TIMEOUT = (1.0, 1.0)
LOST_AFTER = 4.0  # s: a launch file's host_timeout
# a process that needs SIGTERM: the agent's SIGINT alone does not end it
STUBBORN = [
    "@PYTHON@",
    "-c",
    "import signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN); "
    "print('up', flush=True); time.sleep(300)",
]


class Driver:
    """``drive_host.py`` in namespace A, its output lines collected."""

    def __init__(self, two_hosts, tmp_path, procs: dict):
        spec = {
            "host": {"name": "b", **two_hosts.host_table()},
            "run_dir": str(tmp_path / "run"),
            "stop_timeout": list(STOP_TIMEOUT),
            "lost_after": LOST_AFTER,
            "procs": procs,
        }
        (tmp_path / "spec.json").write_text(json.dumps(spec))
        import sys
        from pathlib import Path

        script = Path(__file__).with_name("drive_host.py")
        self.proc = subprocess.Popen(
            two_hosts.rig.in_a([sys.executable, str(script), str(tmp_path / "spec.json")]),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())

    def wait_for(self, prefix: str, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in list(self.lines):
                if line.startswith(prefix):
                    return line
            time.sleep(0.05)
        raise AssertionError(f"no {prefix!r} in {timeout} s: " + "\n".join(self.lines[-20:]))

    def close(self):
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10)


def gone_within(pids: list[int], timeout: float) -> float:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if not any(
            psutil.pid_exists(p) and psutil.Process(p).status() != psutil.STATUS_ZOMBIE
            for p in pids
        ):
            return time.monotonic() - t0
        time.sleep(0.05)
    raise AssertionError(f"processes {pids} still there after {timeout} s")


def test_sigkilled_launcher_side_leaves_nothing_on_b(two_hosts, tmp_path):
    d = Driver(two_hosts, tmp_path, {"stubborn": STUBBORN})
    try:
        pid = int(d.wait_for("started stubborn", 60).split()[2])
        d.wait_for("out stubborn up", 30)
        on_b = two_hosts.b_processes()
        assert pid in on_b and len(on_b) >= 2  # the agent and its child
        d.proc.send_signal(signal.SIGKILL)
        took = gone_within(on_b, sum(STOP_TIMEOUT) + 5.0)
        assert took < sum(STOP_TIMEOUT) + 5.0
        assert not list(two_hosts.tmp_b.glob("**/remote-*"))  # its run dir removed
    finally:
        d.close()


def test_a_cut_connection_stops_b_and_the_launcher_side_knows(two_hosts, tmp_path):
    r = two_hosts.rig
    d = Driver(two_hosts, tmp_path, {"stubborn": STUBBORN})
    dev = f"rglb{r.ns_b.rsplit('-', 1)[1]}"
    try:
        pid = int(d.wait_for("started stubborn", 60).split()[2])
        d.wait_for("out stubborn up", 30)
        on_b = two_hosts.b_processes()
        assert pid in on_b
        subprocess.run(["ip", "-n", r.ns_b, "link", "set", dev, "down"], check=True)
        took = gone_within(on_b, LOST_AFTER + sum(STOP_TIMEOUT) + 5.0)
        assert took > 1.0  # nothing said it: only the silence ended it
        line = d.wait_for("ended stubborn", LOST_AFTER + 5.0)
        assert line.endswith("lost"), line
    finally:
        subprocess.run(["ip", "-n", r.ns_b, "link", "set", dev, "up"], check=True)
        d.close()


pytestmark = pytest.mark.timeout(120)
