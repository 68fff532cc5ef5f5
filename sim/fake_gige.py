"""Aravis's fake GigE Vision camera as a stand-in for the rig's cameras.

``arv-fake-gv-camera-0.8`` (Debian's ``aravis-tools``) speaks the real protocols: GVCP
control and GVSP streaming over UDP, a GenICam XML with ``TriggerMode``, ``TriggerSoftware``,
``PixelFormat``, ``ExposureTimeAbs``, ``GainRaw``. Its images are a diagonal ramp: in Mono8,
pixel (x, y) of frame ``frame_id`` is ``((x + y + frame_id) % 255) * (1 + gain +
log10(exposure_us / 1e4))``, clipped to 0..255 (``ramp_mono8``; Mono16: ``ramp_mono16``), so
a test can tell a complete frame, and which frame it is, from its pixels.

Every camera needs an address of its own: the control port (UDP 3956) of two cameras on
one address is answered by whichever bound last. The addresses are loopback aliases
(``127.0.77.N``, added to ``lo`` when missing: needs CAP_NET_ADMIN, i.e. root).

``python -m sim.fake_gige --address 127.0.77.1 --serial RL-cam0 [--loss 20]`` makes sure of
the address and then becomes the fake camera (``exec``): killing that process is
unplugging the camera. Launch files start one per rig camera this way.
"""

from __future__ import annotations

import argparse
import errno
import ipaddress
import os
import shutil
import socket
import subprocess
import sys
import time

import numpy as np

FAKE = "arv-fake-gv-camera-0.8"
GVCP_PORT = 3956
NET = "127.0.77"  # the aliases' prefix: addresses NET.1 .. NET.254


class FakeCameraError(RuntimeError):
    """A fake camera cannot be started here; the message says what is missing."""


def address(i: int) -> str:
    """The i-th fake camera address (i >= 1)."""
    if not 1 <= i <= 254:
        raise ValueError(f"fake camera index must be 1..254, got {i}")
    return f"{NET}.{i}"


def _lo_addresses() -> set[str]:
    out = subprocess.run(
        ["ip", "-4", "-o", "addr", "show"], capture_output=True, text=True, timeout=10
    )
    return {w.split("/")[0] for line in out.stdout.splitlines() for w in line.split()[3:4]}


def ensure_loopback(addr: str) -> None:
    """Make ``addr`` (a 127.x.y.z address) an address of ``lo`` unless it is one already."""
    ip = ipaddress.ip_address(addr)
    if not ip.is_loopback:
        raise FakeCameraError(f"fake camera address {addr} is not a loopback address")
    if shutil.which("ip") is None:
        raise FakeCameraError(
            "the 'ip' command (iproute2) is missing: cannot add loopback "
            f"address {addr} for a fake camera"
        )
    if addr in _lo_addresses():
        return
    p = subprocess.run(
        ["ip", "addr", "add", f"{addr}/32", "dev", "lo"], capture_output=True, text=True, timeout=10
    )
    if p.returncode != 0 and addr not in _lo_addresses():
        raise FakeCameraError(
            f"cannot add loopback address {addr} for a fake camera "
            f"(`ip addr add {addr}/32 dev lo`: {p.stderr.strip()}; needs root)"
        )


def address_in_use(addr: str) -> bool:
    """True when some socket (another camera) already holds GVCP's port on ``addr``."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind((addr, GVCP_PORT))
        return False
    except OSError as e:
        if e.errno == errno.EADDRINUSE:
            return True
        raise
    finally:
        s.close()


def free_address(first: int = 1) -> str:
    """The first fake camera address from index ``first`` on that no camera holds."""
    for i in range(first, 255):
        a = address(i)
        if not address_in_use(a):  # binding 127.x needs no alias: lo routes all of 127/8
            ensure_loopback(a)
            return a
    raise FakeCameraError(f"no free fake camera address in {NET}.{first}..254")


def free_net(n: int, first: int = 78) -> str:
    """A prefix ``127.0.K`` (K >= ``first``) whose addresses .1 .. .n no camera holds, for a
    launch file's ``cam_net``; the addresses are made loopback aliases."""
    for k in range(first, 255):
        net = f"127.0.{k}"
        if not any(address_in_use(f"{net}.{i}") for i in range(1, n + 1)):
            for i in range(1, n + 1):
                ensure_loopback(f"{net}.{i}")
            return net
    raise FakeCameraError(f"no 127.0.K prefix with {n} free fake camera addresses")


def unavailable_reason() -> str:
    """Why fake cameras cannot run on this machine, or "" when they can."""
    if shutil.which(FAKE) is None:
        return f"{FAKE} not found (Debian package aravis-tools; `make setup` installs it)"
    try:
        from nodes.lib.aravis import load_aravis

        load_aravis()
    except Exception as e:  # the reason is the message: shown as the skip reason
        return str(e)
    try:
        ensure_loopback(address(254))
    except FakeCameraError as e:
        return str(e)
    return ""


def argv(addr: str, serial: str, loss: int = 0) -> list[str]:
    """The fake camera's command line."""
    a = [FAKE, "-i", addr, "-s", serial]
    if loss:
        a += ["-r", str(int(loss))]
    return a


def start(
    addr: str, serial: str, loss: int = 0, log=None, timeout: float = 5.0
) -> subprocess.Popen:
    """Start a fake camera on ``addr``; returns once its control port is bound."""
    ensure_loopback(addr)
    if address_in_use(addr):
        raise FakeCameraError(f"address {addr} is in use by another GigE Vision camera")
    p = subprocess.Popen(
        argv(addr, serial, loss), stdout=log or subprocess.DEVNULL, stderr=subprocess.STDOUT
    )
    end = time.monotonic() + timeout
    while not address_in_use(addr):
        if p.poll() is not None:
            raise FakeCameraError(f"fake camera {serial} on {addr} exited with {p.returncode}")
        if time.monotonic() > end:
            p.kill()
            raise FakeCameraError(f"fake camera {serial} on {addr} did not bind within {timeout} s")
        time.sleep(0.02)
    return p


def ramp_mono8(
    width: int, height: int, frame_id: int, exposure_us: float = 1e4, gain: float = 0.0
) -> np.ndarray:
    """The fake camera's Mono8 image of frame ``frame_id``: (height, width) uint8."""
    y, x = np.mgrid[0:height, 0:width]
    scale = 1.0 + gain + np.log10(exposure_us / 1e4)
    v = ((x + y + int(frame_id)) % 255).astype(np.float64) * scale
    return np.clip(v, 0, 255).astype(np.uint8)


def ramp_mono16(width: int, height: int, frame_id: int) -> np.ndarray:
    """The fake camera's Mono16 image of frame ``frame_id`` at exposure 1e4 us, gain 0:
    (height, width) uint16, ``(x + y + frame_id) * 256 mod 65535``."""
    y, x = np.mgrid[0:height, 0:width]
    return (((x + y + int(frame_id)) * 256) % 65535).astype(np.uint16)


def main(args=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim.fake_gige", description=__doc__.split("\n")[0])
    ap.add_argument("--address", required=True, help="loopback address, e.g. 127.0.77.1")
    ap.add_argument("--serial", required=True)
    ap.add_argument("--loss", type=int, default=0, help="GVSP packets lost per thousand")
    a = ap.parse_args(args)
    try:
        if shutil.which(FAKE) is None:
            raise FakeCameraError(f"{FAKE} not found (Debian package aravis-tools)")
        ensure_loopback(a.address)
        if address_in_use(a.address):
            raise FakeCameraError(f"address {a.address} is in use by another GigE Vision camera")
    except FakeCameraError as e:
        print(f"fake_gige: {e}", file=sys.stderr)
        return 2
    sys.stdout.flush()
    os.execvp(FAKE, argv(a.address, a.serial, a.loss))
    return 0  # not reached


if __name__ == "__main__":
    sys.exit(main())
