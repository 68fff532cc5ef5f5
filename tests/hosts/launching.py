"""``regolab launch`` run on host A of the rig (inside namespace A), its output collected."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

REGOLAB = str(Path(sys.executable).with_name("regolab"))


def hosts_table(two_hosts, **extra) -> str:
    """``[hosts.b]`` of a launch file for the rig's host B (``extra``: more keys, TOML)."""
    import json

    b = two_hosts.host_table()
    lines = ["[hosts.b]"] + [f"{k} = {json.dumps(v)}" for k, v in {**b, **extra}.items()]
    return "\n".join(lines) + "\n"


class LaunchOnA:
    """``regolab launch FILE ARGS --run-dir FOLDER/run`` in namespace A, cwd ``folder``."""

    def __init__(self, two_hosts, launch_file: Path, folder: Path, *args: str):
        self.rig = two_hosts.rig
        self.run_dir = folder / "run"
        argv = [REGOLAB, "launch", str(launch_file), *args, "--run-dir", str(self.run_dir)]
        self.proc = subprocess.Popen(
            self.rig.in_a(argv),
            cwd=folder,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        with open(self.run_dir.with_name("launch.log"), "w") as log:  # to read after a failure
            for line in self.proc.stdout:
                self.lines.append(line.rstrip())
                log.write(line)
                log.flush()

    def wait_for(self, text: str, timeout: float) -> str:
        """The first output line containing ``text``; fails after ``timeout`` s or at exit."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in list(self.lines):
                if text in line:
                    return line
            if self.proc.poll() is not None:
                break
            time.sleep(0.1)
        raise AssertionError(f"no {text!r} in {timeout} s:\n" + self.tail())

    def count(self, text: str) -> int:
        return sum(text in line for line in list(self.lines))

    def wait(self, timeout: float) -> int:
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise AssertionError(f"the run did not end in {timeout} s:\n" + self.tail()) from None

    def tail(self, n: int = 60) -> str:
        keep = [line for line in self.lines if "axis_state" not in line]
        return "\n".join(keep[-n:])

    def regolab(self, *args: str, timeout: float = 30) -> subprocess.CompletedProcess:
        """``regolab --run-dir RUN ARGS`` on host A."""
        argv = [REGOLAB, "--run-dir", str(self.run_dir), *args]
        return subprocess.run(self.rig.in_a(argv), capture_output=True, text=True, timeout=timeout)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(30)
