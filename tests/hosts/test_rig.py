"""The rig itself: A reaches B's sshd over the veth pair with the run's key, and B's sessions
see their own temporary folder."""

from __future__ import annotations

import subprocess

from . import rig as rigmod


def test_a_runs_a_command_on_b_over_ssh(two_hosts):
    r = two_hosts.rig
    out = subprocess.run(
        r.in_a(
            [
                "ssh",
                *r.ssh_options(),
                "-o",
                "BatchMode=yes",
                f"root@{rigmod.ADDR_B}",
                'echo "$TMPDIR"; ip -4 -o addr show',
            ]
        ),
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0] == str(two_hosts.tmp_b)
    assert rigmod.ADDR_B in out.stdout and rigmod.ADDR_A not in out.stdout
