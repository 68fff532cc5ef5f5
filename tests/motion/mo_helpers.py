"""Helpers of the motion and camera tests: a real CAN hub, drive and node processes."""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from nodes.lib import datasets
from nodes.runtime.launch import node_argv, node_env
from nodes.runtime.sched import set_nice
from tests.runtime.rt_helpers import wait_for  # noqa: F401  (the tests import it from here)

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable
OUR_EDS = str(datasets.DRIVE_EDS)
VENDOR_EDS = str(datasets.VENDOR_EDS)
# fast axes keep the tests short: 1 m/s, 2 m/s^2
FAST = ["-p", "velocity=1.0", "-p", "acceleration=4.0", "-p", "homing_velocity=1.0"]


# the simulated hardware (hub, drives) runs first, as the launch files run it: hardware keeps
# its own timing. The motion node under test runs at the default priority.
SIM_NICE = -10


def env() -> dict[str, str]:
    """The environment of a process a test starts (a node's)."""
    return node_env()


def free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class Procs:
    """Processes started by a test, stopped (and reaped) at the end, youngest first."""

    def __init__(self, tmp: Path):
        self.tmp = Path(tmp)
        self.run_dir = self.tmp / "run"
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen] = {}
        self.port = free_port()
        self.channel = f"ws://127.0.0.1:{self.port}/"

    def start(self, name: str, argv: list[str], nice: int = 0) -> subprocess.Popen:
        log = open(self.tmp / f"{name}.log", "a")
        p = subprocess.Popen(
            argv,
            env=env(),
            stdout=log,
            stderr=subprocess.STDOUT,
            cwd=ROOT,
            preexec_fn=(lambda: set_nice(nice)) if nice else None,
        )
        self.procs[name] = p
        return p

    def hub(self):
        from nodes.lib.canbus import wait_tcp

        p = self.start(
            "hub",
            [
                PY,
                "-m",
                "can_remote",
                "-H",
                "127.0.0.1",
                "-p",
                str(self.port),
                "-i",
                "virtual",
                "-c",
                "0",
            ],
            nice=SIM_NICE,
        )
        wait_tcp(self.port)
        return p

    def drive(self, name: str, node_id: int, eds: str = OUR_EDS, phys_m: float = 0.2):
        params = {
            "channel": self.channel,
            "node_id": node_id,
            "eds": eds,
            "phys_m": phys_m,
            "state_file": str(self.tmp / (name + ".json")),
        }
        argv = node_argv(
            "sim.drive", name, params, run_dir=self.run_dir, extra=["--log-level", "WARNING"]
        )
        return self.start(name, argv, nice=SIM_NICE)

    def node(self, name: str, module: str, *args: str):
        return self.start(name, node_argv(module, name, run_dir=self.run_dir, extra=args))

    def log(self, name: str) -> str:
        p = self.tmp / f"{name}.log"
        return p.read_text() if p.exists() else ""

    def kill(self, name: str, sig=9) -> None:
        p = self.procs.pop(name)
        p.send_signal(sig)
        p.wait(10)

    def close(self) -> None:
        for name in reversed(list(self.procs)):
            p = self.procs[name]
            if p.poll() is None:
                p.terminate()
        for p in self.procs.values():
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        self.procs.clear()


class Collector:
    """Subscribes to topics of a run in a thread and keeps every message, with arrival time."""

    def __init__(self, run_dir, topics: dict[str, str]):
        from nodes.runtime import Subscriber

        self.subs = {
            t: Subscriber(run_dir, t, pol, node=f"test-{t.replace('/', '-')}")
            for t, pol in topics.items()
        }
        self.msgs: dict[str, list] = {t: [] for t in topics}
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._threads = [threading.Thread(target=self._run, args=(t,), daemon=True) for t in topics]
        for th in self._threads:
            th.start()

    def _run(self, topic):
        sub = self.subs[topic]
        while not self._stop.is_set():
            m = sub.recv(0.1)
            if m is not None:
                with self._lock:
                    self.msgs[topic].append((time.monotonic(), m))

    def get(self, topic, mtype=None, **match):
        with self._lock:
            out = [m for _, m in self.msgs[topic]]
        return [
            m
            for m in out
            if (mtype is None or m.type == mtype)
            and all(m.fields.get(k) == v for k, v in match.items())
        ]

    def stamped(self, topic):
        with self._lock:
            return list(self.msgs[topic])

    def close(self):
        self._stop.set()
        for th in self._threads:
            th.join(2)
        for s in self.subs.values():
            s.close()
