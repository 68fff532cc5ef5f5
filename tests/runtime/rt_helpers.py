"""Helpers of the runtime tests: start fixture nodes and launches, read their logs."""

import json
import subprocess
import sys
import time
from pathlib import Path

from nodes.runtime.launch import node_argv, node_env

ROOT = Path(__file__).resolve().parents[2]
FIXTURES = Path(__file__).resolve().parent / "fixtures"
PY = sys.executable


def env():
    """A node's environment, with the fixture nodes importable."""
    return node_env(pythonpath=[FIXTURES])


if str(FIXTURES) not in sys.path:
    sys.path.insert(0, str(FIXTURES))


STARTED: list[subprocess.Popen] = []  # killed after each test (conftest), even a failed one


def node(module, *args, run_dir, **kw):
    p = subprocess.Popen(
        node_argv(module, run_dir=run_dir, extra=args),
        env=env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        **kw,
    )
    STARTED.append(p)
    return p


def kill_started():
    while STARTED:
        p = STARTED.pop()
        if p.poll() is None:
            p.kill()
            try:
                p.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                pass


def launch(toml_text, tmp_path, *args, wait=True, timeout=120):
    f = tmp_path / "test.toml"
    f.write_text(toml_text)
    cmd = [
        PY,
        "-m",
        "nodes.runtime.cli",
        "launch",
        str(f),
        "--run-dir",
        str(tmp_path / "run"),
        *args,
    ]
    p = subprocess.Popen(
        cmd, env=env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    STARTED.append(p)
    if not wait:
        return p
    out, _ = p.communicate(timeout=timeout)
    return p.returncode, out


def read_log(path):
    path = Path(path)
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def wait_for(cond, timeout=30.0, step=0.05):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(step)
    return cond()


def alive(pid):
    from nodes.runtime.registry import pid_alive

    return pid_alive(pid)


def node_pids(run_dir):
    from nodes.runtime import registry

    return {n["node"]: n["pid"] for n in registry.nodes(Path(run_dir))}


def may_realtime() -> bool:
    """Whether a process started here may put itself on SCHED_FIFO (root with CAP_SYS_NICE,
    or an RLIMIT_RTPRIO that allows it; a container's root may lack the capability)."""
    probe = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"
    return subprocess.run([PY, "-c", probe], capture_output=True).returncode == 0
