"""Running launch files as a user would, in real processes, for the end-to-end tests."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[2]
REGOLAB = str(Path(sys.executable).with_name("regolab"))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Run:
    """``regolab launch FILE args...`` in the background; its output collected, its
    process tree tracked (every pid it ever had, to check that none outlives it)."""

    def __init__(self, launch_file: str, run_dir: Path, *args: str, sets: tuple[str, ...] = ()):
        cmd = [REGOLAB, "launch", str(ROOT / launch_file), *args, "--run-dir", str(run_dir)]
        for s in sets:
            cmd += ["--set", s]
        self.run_dir = run_dir
        self.lines: list[str] = []
        self.pids: set[int] = set()
        self.proc = subprocess.Popen(
            cmd,
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,
        )
        threading.Thread(target=self._read, daemon=True).start()
        threading.Thread(target=self._track, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None  # started with stdout=PIPE
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def _track(self) -> None:
        while self.proc.poll() is None:
            try:
                self.pids.update(
                    c.pid for c in psutil.Process(self.proc.pid).children(recursive=True)
                )
            except psutil.NoSuchProcess:
                break
            time.sleep(0.2)

    def wait_for(self, text: str, timeout: float) -> str:
        """The first output line containing ``text``; fails after ``timeout`` s or at exit."""
        t0 = time.monotonic()
        seen = 0
        while time.monotonic() - t0 < timeout:
            for line in self.lines[seen:]:
                if text in line:
                    return line
            seen = len(self.lines)
            if self.proc.poll() is not None and seen == len(self.lines):
                break
            time.sleep(0.1)
        raise AssertionError(
            f"no line with {text!r} within {timeout} s; last lines:\n" + self.tail()
        )

    def count(self, text: str) -> int:
        return sum(text in line for line in list(self.lines))

    def wait_for_count(self, text: str, n: int, timeout: float) -> None:
        """Until ``n`` output lines contain ``text``; fails after ``timeout`` s or at exit."""
        t0 = time.monotonic()
        while self.count(text) < n:
            if time.monotonic() - t0 > timeout or self.proc.poll() is not None:
                raise AssertionError(
                    f"{self.count(text)} of {n} lines with {text!r} within "
                    f"{timeout} s; last lines:\n" + self.tail()
                )
            time.sleep(0.05)

    def node_pid(self, name: str, timeout: float = 30.0, other_than: int | None = None) -> int:
        """The pid of node ``name`` while it lives; a respawned node's entry is the killed
        process's until the new one registers, so a dead entry, or ``other_than`` (the pid
        it had), is waited out."""
        from nodes.runtime import registry

        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            for n in registry.nodes(self.run_dir):
                if n.get("node") == name and n.get("alive") and n["pid"] != other_than:
                    return int(n["pid"])
            time.sleep(0.05)
        raise AssertionError(f"node {name!r} not alive in the run's registry within {timeout} s")

    def wait(self, timeout: float) -> int:
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(
                f"the run did not end within {timeout} s; last lines:\n" + self.tail()
            ) from None

    def signal(self, sig: int) -> None:
        self.proc.send_signal(sig)

    def kill(self) -> None:
        for pid in [self.proc.pid, *self.pids]:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass

    def alive(self) -> list[int]:
        return [
            p
            for p in self.pids | {self.proc.pid}
            if psutil.pid_exists(p) and psutil.Process(p).status() != psutil.STATUS_ZOMBIE
        ]

    def tail(self, n: int = 40) -> str:
        return "\n".join(line for line in self.lines if "axis_state" not in line)[-6000:]
