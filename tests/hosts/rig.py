"""Two hosts on one machine: network namespaces A and B joined by a veth pair, each with its
own address, and Debian's OpenSSH server inside B with a key made for the run.

Nothing of the system's configuration is touched: the sshd has its own config, port, host
key, authorized_keys and pid file in a temporary folder, and the client its own key and
known_hosts. ``Rig.close()`` stops the sshd and deletes both namespaces (the veth pair goes
with them). The addresses are in 198.18.0.0/15, the range kept for benchmarking networks,
and exist only inside the two namespaces.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

SSHD = "/usr/sbin/sshd"
ADDR_A = "198.18.19.1"
ADDR_B = "198.18.19.2"
SSH_PORT = 2222


def why_not() -> str | None:
    """The reason this machine cannot hold the rig, or None if it can."""
    if os.geteuid() != 0:
        return "needs root (ip netns, a veth pair, an sshd on its own port)"
    for tool in ("ip", "ssh", "ssh-keygen"):
        if shutil.which(tool) is None:
            return f"needs {tool} (Debian's iproute2 / openssh-client)"
    if not Path(SSHD).is_file():
        return f"needs {SSHD} (Debian's openssh-server: `make setup` installs it)"
    probe = f"rgl-probe-{os.getpid()}"
    r = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if r.returncode != 0:
        return f"cannot make a network namespace here: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def _run(*argv: str) -> None:
    r = subprocess.run(argv, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)}: {r.stderr.strip() or r.returncode}")


@dataclass
class Rig:
    folder: Path
    ns_a: str
    ns_b: str
    sshd: subprocess.Popen | None = None
    key: Path = field(init=False)
    known_hosts: Path = field(init=False)

    def __post_init__(self) -> None:
        self.key = self.folder / "client_key"
        self.known_hosts = self.folder / "known_hosts"

    def in_a(self, argv: list[str]) -> list[str]:
        """``argv`` run inside namespace A (the launcher's host)."""
        return ["ip", "netns", "exec", self.ns_a, *argv]

    def in_b(self, argv: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.ns_b, *argv]

    def ssh_options(self) -> list[str]:
        """The options a client on A needs for B's sshd (as a launch file's ``ssh``)."""
        return [
            "-p",
            str(SSH_PORT),
            "-i",
            str(self.key),
            "-o",
            f"UserKnownHostsFile={self.known_hosts}",
            "-o",
            "StrictHostKeyChecking=yes",
            "-o",
            "IdentitiesOnly=yes",
            "-F",
            "/dev/null",
        ]

    def close(self) -> None:
        if self.sshd is not None and self.sshd.poll() is None:
            self.sshd.send_signal(signal.SIGTERM)
            try:
                self.sshd.wait(5)
            except subprocess.TimeoutExpired:
                self.sshd.kill()
                self.sshd.wait(5)
        for ns in (self.ns_a, self.ns_b):
            # processes still inside keep a namespace alive; the test stops its own first
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def start(folder: Path, env_b: dict[str, str] | None = None) -> Rig:
    """Namespaces, veth pair, addresses, and B's sshd listening on ``ADDR_B:SSH_PORT``;
    ``env_b`` is set in every session on B (sshd's SetEnv), e.g. another TMPDIR."""
    folder.mkdir(parents=True, exist_ok=True)
    tag = f"{os.getpid() % 100000}"
    rig = Rig(folder, f"rgl-a-{tag}", f"rgl-b-{tag}")
    try:
        _run("ip", "netns", "add", rig.ns_a)
        _run("ip", "netns", "add", rig.ns_b)
        va, vb = f"rgla{tag}", f"rglb{tag}"
        _run(
            "ip",
            "link",
            "add",
            va,
            "netns",
            rig.ns_a,
            "type",
            "veth",
            "peer",
            vb,
            "netns",
            rig.ns_b,
        )
        for ns, dev, addr in ((rig.ns_a, va, ADDR_A), (rig.ns_b, vb, ADDR_B)):
            _run("ip", "-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
            _run("ip", "-n", ns, "link", "set", dev, "up")
            _run("ip", "-n", ns, "link", "set", "lo", "up")
        host_key = folder / "host_key"
        _run("ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-f", str(host_key))
        _run("ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-f", str(rig.key))
        (folder / "authorized_keys").write_text(Path(f"{rig.key}.pub").read_text())
        pub = Path(f"{host_key}.pub").read_text().split()
        rig.known_hosts.write_text(f"[{ADDR_B}]:{SSH_PORT} {pub[0]} {pub[1]}\n")
        config = folder / "sshd_config"
        lines = [
            f"ListenAddress {ADDR_B}:{SSH_PORT}",
            f"HostKey {host_key}",
            f"AuthorizedKeysFile {folder / 'authorized_keys'}",
            f"PidFile {folder / 'sshd.pid'}",
            "PermitRootLogin prohibit-password",
            "PasswordAuthentication no",
            "KbdInteractiveAuthentication no",
            "UsePAM no",
            "StrictModes no",  # the test's folder is not root's home
            "PrintMotd no",
            "LogLevel ERROR",
        ]
        if env_b:
            lines.append("SetEnv " + " ".join(f"{k}={v}" for k, v in env_b.items()))
        config.write_text("\n".join(lines) + "\n")
        # sshd's privilege separation needs its empty folder (Debian's service makes it)
        Path("/run/sshd").mkdir(mode=0o755, exist_ok=True)
        rig.sshd = subprocess.Popen(
            rig.in_b([SSHD, "-D", "-e", "-f", str(config)]),
            stdout=subprocess.DEVNULL,
            stderr=open(folder / "sshd.log", "wb"),  # noqa: SIM115 - sshd's whole life
        )
        _wait_listening(rig)
    except BaseException:
        rig.close()
        raise
    return rig


def _wait_listening(rig: Rig, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    probe = [
        "python3",
        "-c",
        f"import socket; socket.create_connection(({ADDR_B!r}, {SSH_PORT}), 0.5).close()",
    ]
    while time.monotonic() < deadline:
        if rig.sshd is not None and rig.sshd.poll() is not None:
            raise RuntimeError(
                f"sshd exited with {rig.sshd.returncode}: "
                + (rig.folder / "sshd.log").read_text(errors="replace")
            )
        if subprocess.run(rig.in_a(probe), capture_output=True).returncode == 0:
            return
        time.sleep(0.1)
    raise RuntimeError(f"sshd in {rig.ns_b} not listening on {ADDR_B}:{SSH_PORT} in {timeout} s")


__all__ = ["Rig", "start", "why_not", "ADDR_A", "ADDR_B", "SSH_PORT"]
