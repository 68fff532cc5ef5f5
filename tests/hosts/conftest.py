"""The two-host rig (``rig.py``) as a fixture: skipped, with the reason, where it cannot run.

Host B gets a checkout of its own (the code linked from this one, its own ``out/``) and its
own temporary folder (TMPDIR, so its run directories are not this host's): the two hosts
share no file of a run, as two machines would not.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest

from . import rig as rigmod

ROOT = Path(__file__).resolve().parents[2]
CODE_SKIP = {".git", "out", ".pytest_cache", ".mypy_cache", ".ruff_cache", ".hypothesis"}


@dataclass
class TwoHosts:
    rig: rigmod.Rig
    checkout_b: Path  # the checkout's path on B
    tmp_b: Path  # B's TMPDIR (and XDG_RUNTIME_DIR in it): its run directories are there

    def host_table(self) -> dict:
        """Host B as a launch file's ``[hosts.b]`` (and ``hosts.HostSpec``'s fields)."""
        return {
            "address": rigmod.ADDR_B,
            "user": "root",
            "checkout": str(self.checkout_b),
            "ssh": self.rig.ssh_options(),
        }

    def b_processes(self) -> list[int]:
        """The pids of every process of B's ssh sessions (the agent and its children)."""
        import psutil

        out = []
        for p in psutil.process_iter(["environ"]):
            try:
                env = p.info["environ"] or {}
            except (psutil.Error, OSError):
                continue
            if env.get("TMPDIR") == str(self.tmp_b):
                out.append(p.pid)
        return out


def _checkout_for_b(dest: Path) -> Path:
    dest.mkdir(parents=True)
    for entry in ROOT.iterdir():
        if entry.name not in CODE_SKIP:
            (dest / entry.name).symlink_to(entry)
    (dest / "out").mkdir()
    return dest


@pytest.fixture(scope="session")
def two_hosts(tmp_path_factory):
    reason = rigmod.why_not()
    if reason:
        pytest.skip(f"two-host rig: {reason}")
    folder = tmp_path_factory.mktemp("hosts")
    tmp_b = folder / "tmp_b"
    tmp_b.mkdir()
    checkout = _checkout_for_b(folder / "checkout_b")
    xdg_b = tmp_b / "run"
    xdg_b.mkdir(mode=0o700)
    r = rigmod.start(folder / "rig", env_b={"TMPDIR": str(tmp_b), "XDG_RUNTIME_DIR": str(xdg_b)})
    try:
        yield TwoHosts(r, checkout, tmp_b)
    finally:
        r.close()
