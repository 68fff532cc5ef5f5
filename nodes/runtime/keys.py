"""CURVE keys for tcp topics between hosts: ``regolab keys DIR``.

DIR/server.key, server.key_secret   the publishers' identity (copy to every publishing host)
DIR/client.key, client.key_secret   a subscriber identity (copy to every subscribing host)
DIR/authorized/                     public keys the publishers accept (ZAP); add a client by
                                    copying its ``.key`` here
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path


def make_keys(directory: str | os.PathLike, force: bool = False) -> list[str]:
    import zmq.auth

    d = Path(directory)
    if (d / "server.key_secret").exists() and not force:
        raise SystemExit(f"regolab keys: {d} already holds keys (use --force to replace them)")
    d.mkdir(parents=True, exist_ok=True)
    (d / "authorized").mkdir(exist_ok=True)
    zmq.auth.create_certificates(str(d), "server")
    zmq.auth.create_certificates(str(d), "client")
    for name in ("server.key_secret", "client.key_secret"):
        os.chmod(d / name, 0o600)
    shutil.copy(d / "client.key", d / "authorized" / "client.key")
    return [f"wrote {d}/server.key[_secret], {d}/client.key[_secret], {d}/authorized/client.key"]
