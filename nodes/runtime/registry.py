"""The run directory: where the processes of one run find each other.

A run directory (``REGOLAB_RUN_DIR``; the launcher makes one per launch, ``<launcher pid>`` in
the folder ``root_dir()`` gives) holds small JSON files, each written atomically by
its owner, so that any process on the host (a node started by hand, a test, ``regolab echo``)
can discover the running system without a broker::

    launch.json                    the launcher: pid, file, topic policies, expected subscribers
    nodes/<node>.json              a node's heartbeat (pid, state, uptime, topic stats), every 1 s
    topics/<topic>/<pid>-<n>.json  a publisher: endpoint, policy, message types, CURVE server key
    subs/<topic>/<pid>-<n>.json    a subscriber's interest (publishers wait until it connects)
    services/<service>/<pid>.json  a service endpoint (replicas: one each, calls are shared out)
    ipc/                           the ipc:// sockets

``<root>/runs/<pid>`` names the run directory of each live launcher, so that introspection
from another shell finds the newest running system by itself.

The root is ``$XDG_RUNTIME_DIR/regolab`` when XDG_RUNTIME_DIR is set, else ``/tmp/regolab-<uid>``
(the temporary folder: ``$TMPDIR`` if set), made 0700. It is refused (``RunRootError``) when
another user owns it or group or others can write it: whoever controls it sees, fakes or
replaces every run registered there.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import pwd
import stat
import tempfile
import time
from pathlib import Path

from .atomic import write_text

POLICIES = ("lossless", "latest", "work")
_entries = itertools.count()
MIRRORED_ALIVE_S = 5.0  # a node of another host beats every 1 s; its entry is mirrored in 0.2 s


class RunRootError(RuntimeError):
    """The folder of the run directories is not this user's alone; the text names it, its
    owner and mode, and what to do."""


def root_dir() -> Path:
    """The folder of this user's run directories (the module's docstring says which one):
    made 0700 when missing, checked every time (``RunRootError``)."""
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    root = Path(xdg) / "regolab" if xdg else Path(tempfile.gettempdir()) / f"regolab-{os.getuid()}"
    root.mkdir(mode=0o700, parents=True, exist_ok=True)
    check_private(root)
    return root


def _user(uid: int) -> str:
    try:
        return f"uid {uid} ({pwd.getpwuid(uid).pw_name})"
    except KeyError:
        return f"uid {uid}"


def check_private(folder: Path) -> None:
    """Raise ``RunRootError`` unless ``folder`` is a directory (not a symbolic link) that this
    user owns and only this user can write."""
    st = os.lstat(folder)
    me = os.geteuid()
    problems = []
    if st.st_uid != me:
        problems.append(f"another user owns it (you are {_user(me)})")
    if not stat.S_ISDIR(st.st_mode):
        problems.append("it is not a directory (a link or a file)")
    elif st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        problems.append("group or others can write it")
    if not problems:
        return
    if st.st_uid != me or not stat.S_ISDIR(st.st_mode):
        fix = f"Remove it (as root or its owner: rm -rf {folder})"
    else:
        fix = f"Make it yours alone (chmod 700 {folder}) or remove it"
    raise RunRootError(
        f"refusing the run folder {folder} (owner {_user(st.st_uid)}, mode "
        f"{stat.filemode(st.st_mode)}, {stat.S_IMODE(st.st_mode):04o}): "
        + " and ".join(problems)
        + f", so others could see, fake or replace the runs registered there. {fix}, "
        "or set XDG_RUNTIME_DIR to a folder only you can write."
    )


def pid_alive(pid: int) -> bool:
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except (ValueError, OverflowError, TypeError):
        return False
    try:  # a zombie is not alive for our purposes
        with open(f"/proc/{int(pid)}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return True


def live_runs() -> list[Path]:
    """Run directories of live launchers, newest first."""
    runs = []
    d = root_dir() / "runs"
    if d.is_dir():
        for entry in d.iterdir():
            if not entry.name.isdigit():
                continue
            if not pid_alive(int(entry.name)):
                try:
                    entry.unlink()
                except OSError:
                    pass
                continue
            try:
                path = Path(entry.read_text().strip())
                runs.append((entry.stat().st_mtime, path))
            except OSError:
                continue
    return [p for _, p in sorted(runs, reverse=True)]


def resolve_run_dir(explicit: str | os.PathLike | None = None, *, discover: bool = False) -> Path:
    """The run directory: ``explicit``, else ``$REGOLAB_RUN_DIR``, else (with ``discover``) the
    newest live launcher's, else ``default`` in ``root_dir()``. Created if missing."""
    if explicit:
        path = Path(explicit)
    elif os.environ.get("REGOLAB_RUN_DIR"):
        path = Path(os.environ["REGOLAB_RUN_DIR"])
    else:
        runs = live_runs() if discover else []
        path = runs[0] if runs else root_dir() / "default"
    path = path.absolute()
    path.mkdir(parents=True, exist_ok=True)
    return path


def escape(name: str) -> str:
    """A topic or node name as one path component."""
    return name.replace("%", "%25").replace("/", "%2F")


def unescape(name: str) -> str:
    return name.replace("%2F", "/").replace("%25", "%")


def ipc_dir(run_dir: Path) -> Path:
    # sun_path holds 107 bytes: a long run dir gets its sockets in a short hashed one
    d = Path(run_dir) / "ipc"
    if len(str(d)) > 60:
        d = root_dir() / ("ipc-" + hashlib.sha1(str(run_dir).encode()).hexdigest()[:12])
    d.mkdir(parents=True, exist_ok=True)
    return d


def ipc_endpoint(run_dir: Path, stem: str) -> str:
    stem = escape(stem)
    if len(stem) > 30:
        stem = stem[:16] + "-" + hashlib.sha1(stem.encode()).hexdigest()[:10]
    return f"ipc://{ipc_dir(run_dir)}/{stem}"


def write_json(path: Path, data: dict) -> None:
    """Atomic: readers see the old or the new file, never half of one."""
    write_text(path, json.dumps(data))


def read_json(path: Path) -> dict | None:
    try:
        with open(path) as f:
            data = json.load(f)
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def remove(path: Path) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass


def _live_entries(folder: Path) -> list[dict]:
    out: list[dict] = []
    if not folder.is_dir():
        return out
    for f in sorted(folder.glob("*.json")):
        data = read_json(f)
        if data is None:
            continue
        if not pid_alive(data.get("pid", -1)):
            remove(f)
            continue
        data["_file"] = str(f)
        out.append(data)
    return out


def publishers(run_dir: Path, topic: str) -> list[dict]:
    return _live_entries(Path(run_dir) / "topics" / escape(topic))


def subscribers(run_dir: Path, topic: str) -> list[dict]:
    return _live_entries(Path(run_dir) / "subs" / escape(topic))


def _live_names(run_dir: Path, kind: str) -> list[str]:
    """The names in ``<run_dir>/<kind>/`` (topics, services) that have a live entry."""
    d = Path(run_dir) / kind
    if not d.is_dir():
        return []
    return sorted(unescape(p.name) for p in d.iterdir() if p.is_dir() and _live_entries(p))


def entry_file(run_dir: Path, kind: str, name: str) -> Path:
    """A new entry of this process for ``name`` (a topic) in ``<run_dir>/<kind>/``."""
    return Path(run_dir) / kind / escape(name) / f"{os.getpid()}-{next(_entries)}.json"


def topics(run_dir: Path) -> list[str]:
    return _live_names(run_dir, "topics")


def nodes(run_dir: Path) -> list[dict]:
    d = Path(run_dir) / "nodes"
    out = []
    if d.is_dir():
        for f in sorted(d.glob("*.json")):
            data = read_json(f)
            if data is not None:
                if "host" in data:  # mirrored from another host: alive while it beats
                    data["alive"] = time.time() - float(data.get("time", 0)) < MIRRORED_ALIVE_S
                else:
                    data["alive"] = pid_alive(data.get("pid", -1))
                out.append(data)
    return out


def service_servers(run_dir: Path, name: str) -> list[dict]:
    """The live servers of a service (replicas of a node share their services)."""
    return _live_entries(Path(run_dir) / "services" / escape(name))


def services(run_dir: Path) -> list[str]:
    return _live_names(run_dir, "services")


def launch_info(run_dir: Path) -> dict:
    return read_json(Path(run_dir) / "launch.json") or {}


def launch_time(run_dir: Path) -> float:
    """When the launcher started the run (epoch s, its ``launch.json``); now for a node
    started by hand."""
    return float(launch_info(run_dir).get("time", time.time()))


def topic_policy(run_dir: Path, topic: str) -> str | None:
    """The policy of a topic as its publishers or the launch file declare it, None if unknown."""
    for p in publishers(run_dir, topic):
        if p.get("policy") in POLICIES:
            return p["policy"]
    pol = launch_info(run_dir).get("topics", {}).get(topic, {})
    return pol.get("policy") if isinstance(pol, dict) else None
