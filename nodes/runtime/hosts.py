"""Nodes on other hosts: the launcher's side of OpenSSH and the run directory mirrored between
hosts (``nodes/runtime/agent.py`` is the other host's side).

A launch file names its other hosts, and a node block says where it runs::

    [hosts.lab2]
    address = "192.0.2.7"            # what ssh connects to (a name or an address)
    user = "op"                      # default: this user
    checkout = "/home/op/regolab"    # this project's checkout there (its .venv)
    python = ".venv/bin/python"      # relative to checkout, the default
    identity = "~/.ssh/id_ed25519"   # optional: ssh -i; else the user's own keys and config
    ssh = ["-p", "2222"]             # optional: more ssh options
    sync = ["${out}/tiles"]          # optional: folders here whose files are copied there

    [[node]]
    name = "stereo_lab2"
    host = "lab2"

The launcher keeps one ``ssh HOST 'cd CHECKOUT && exec PYTHON -m nodes.runtime.agent'`` per
host: the agent starts, watches and signals that host's processes, and it stops them all when
its standard input (the ssh channel) ends or is silent for the launch file's
``host_timeout`` (default ``LOST_AFTER_S``): a launcher
killed, even by SIGKILL, or a cut connection stops every node on every host.

Discovery across hosts: each side mirrors its run directory's entries (publishers,
subscribers, services, heartbeats, progress) to the other over the channel; a mirrored entry
names its ``host``, and in the folders whose entries are checked for a live pid it carries
the mirroring process's pid (``remote_pid`` the original). A topic whose publishers and
subscribers are on more than one host is bound on tcp at its publisher's host address,
CURVE with the run's keys (made by the launcher and handed to each agent); a topic within one
host stays on ipc (and shared memory).

Protocol: one JSON object per line. Launcher -> agent: ``hello`` (run name, launch info,
keys, stop timeouts), ``start`` (name, argv, env, nice), ``signal`` (name or all), ``reg`` /
``unreg`` (mirrored entries), ``ping``, ``bye``. Agent -> launcher: ``ready`` (run dir, the
addresses of the ssh connection), ``started`` / ``failed`` (pid / why), ``out`` (a line of a
process's output), ``exit`` (status), ``reg`` / ``unreg``, ``ping``.
"""

from __future__ import annotations

import base64
import json
import os
import signal
import subprocess
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from . import registry, watchdog

PING_S = 1.0  # each side says it is there this often
LOST_AFTER_S = 15.0  # default silence after which the other side is gone (a loaded host's
# threads can wait seconds for the CPU: shorter, and a busy run is taken for a lost one)
HOST_KEYS = {"address", "user", "checkout", "python", "identity", "ssh", "sync"}
ADDRESS_MARK = "@HOST_ADDRESS@"  # in a node's --bind: the address of the host it runs on
PYTHON_MARK = "@PYTHON@"  # a command's python: the host's (its checkout's .venv)
FILES_MARK = "@FILES@"  # in a node's parameters: the folder of the files sent with it
# entries mirrored between hosts; in LIVE_DIRS an entry is dropped when its pid is gone
LIVE_DIRS = ("topics", "subs", "services")
MIRRORED_DIRS = (*LIVE_DIRS, "nodes", watchdog.PROGRESS_DIR, watchdog.ENDED_DIR)


class HostError(RuntimeError):
    """A host cannot be reached or its agent fails; the text names the host and why."""


@dataclass
class HostSpec:
    name: str
    address: str
    checkout: str
    user: str = ""
    python: str = ".venv/bin/python"
    identity: str = ""
    ssh: list[str] = field(default_factory=list)
    # folders of the launcher's host whose files are copied to this host as they are
    # completed, at the same path (a relative one: under that host's checkout)
    sync: list[str] = field(default_factory=list)

    def ssh_argv(self, lost_after: float = LOST_AFTER_S) -> list[str]:
        """The ssh command that runs this host's agent (no terminal, no password prompt;
        ssh's own keep-alive ends it when the other side is silent ``lost_after`` s)."""
        argv = ["ssh", "-T", "-o", "BatchMode=yes", "-o", f"ServerAliveInterval={PING_S:g}"]
        argv += [
            "-o",
            f"ServerAliveCountMax={max(1, int(lost_after / PING_S))}",
            "-o",
            "ConnectTimeout=10",
        ]
        if self.identity:
            argv += ["-i", os.path.expanduser(self.identity)]
        argv += list(self.ssh)
        argv.append(f"{self.user}@{self.address}" if self.user else self.address)
        py = self.python if self.python.startswith("/") else f"./{self.python}"
        argv.append(f"cd {_quote(self.checkout)} && exec {_quote(py)} -m nodes.runtime.agent")
        return argv


def _quote(text: str) -> str:
    import shlex

    return shlex.quote(text)


def parse_hosts(raw: Any, where: str) -> dict[str, HostSpec]:
    """The ``[hosts]`` table of a launch file; raises ``ValueError`` naming the key."""
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise ValueError(f"{where}: [hosts] must be a table of [hosts.NAME] tables")
    out = {}
    for name, conf in raw.items():
        key = f"{where}: hosts.{name}"
        if not isinstance(conf, dict):
            raise ValueError(f"{key} must be a table {{address, user, checkout, ...}}")
        bad = set(conf) - HOST_KEYS
        if bad:
            raise ValueError(f"{key}: unknown key(s) {sorted(bad)} (known: {sorted(HOST_KEYS)})")
        for k in ("address", "checkout"):
            if not isinstance(conf.get(k), str) or not conf[k]:
                raise ValueError(f"{key}.{k} is required (a string)")
        for k in ("user", "python", "identity"):
            if not isinstance(conf.get(k, ""), str):
                raise ValueError(f"{key}.{k} must be a string")
        for k, what in (("ssh", "ssh options"), ("sync", "folders")):
            v = conf.get(k, [])
            if not (isinstance(v, list) and all(isinstance(s, str) and s for s in v)):
                raise ValueError(f"{key}.{k} must be a list of {what}")
        out[name] = HostSpec(name=name, **{k: v for k, v in conf.items()})
    return out


class Channel:
    """JSON lines over a byte stream pair; ``send`` is thread-safe, ``recv`` is one reader's."""

    def __init__(self, rfile: IO[bytes], wfile: IO[bytes]):
        self.rfile, self.wfile = rfile, wfile
        self._lock = threading.Lock()
        self.last_heard = time.monotonic()
        self.closed = False

    def send(self, msg: dict) -> bool:
        line = (json.dumps(msg, separators=(",", ":")) + "\n").encode()
        with self._lock:
            if self.closed:
                return False
            try:
                self.wfile.write(line)
                self.wfile.flush()
                return True
            except (OSError, ValueError):
                self.closed = True
                return False

    def recv(self) -> dict | None:
        """The next message; None at the end of the stream."""
        while True:
            try:
                line = self.rfile.readline()
            except (OSError, ValueError):
                line = b""
            if not line:
                self.closed = True
                return None
            self.last_heard = time.monotonic()
            try:
                msg = json.loads(line)
            except ValueError:
                continue  # a line that is not ours (a login banner): not a message
            if isinstance(msg, dict) and isinstance(msg.get("op"), str):
                return msg


def ship_files(
    argv: list[str], cwd: str | None = None, synced: Sequence[str] = ()
) -> tuple[list[str], dict[str, str]]:
    """The files a node's parameters name, to send with it to another host: each string
    parameter (``--params-json``) that is an existing file here becomes
    ``FILES_MARK/<its absolute path>`` (the agent writes it there); returns the new command
    line and {relative name: contents, base64}. Folders and paths that do not exist yet name
    that host's own (a node's outputs stay on its host), and so do files under the ``synced``
    folders (the host's ``sync``: they reach it at the same path, with what is written later)."""
    under = [Path(d).expanduser().absolute() for d in synced]
    out, files = list(argv), {}
    for i, a in enumerate(out[:-1]):
        if a != "--params-json":
            continue
        params = json.loads(out[i + 1])
        for k, v in params.items():
            if not isinstance(v, str) or not v:
                continue
            path = Path(cwd or ".", v).expanduser().absolute()
            if any(path.is_relative_to(d) for d in under):
                continue
            if path.is_file():
                rel = str(path).lstrip("/")
                files[rel] = encode_file(path)
                params[k] = f"{FILES_MARK}/{rel}"
        out[i + 1] = json.dumps(params)
    return out, files


def encode_file(path: Path) -> str:
    return base64.b64encode(Path(path).read_bytes()).decode()


def decode_file(text: str) -> bytes:
    return base64.b64decode(text.encode())


class RegistryMirror:
    """Both halves of mirroring a run directory: ``changes()`` lists what changed among this
    host's own entries since the last call; ``apply(msg, host)`` writes (or removes) an entry
    that another host sent; ``forget()`` removes every entry applied."""

    def __init__(self, run_dir: Path):
        self.run_dir = Path(run_dir)
        self._seen: dict[str, tuple[int, int]] = {}
        self._applied: set[Path] = set()

    def changes(self, to_host: str = "", relay: bool = False) -> list[dict]:
        """This host's own entries that changed, and with ``relay`` (the launcher, which
        joins every host) also those mirrored from other hosts than ``to_host``."""
        now: dict[str, tuple[int, int]] = {}
        out = []
        for sub in MIRRORED_DIRS:
            d = self.run_dir / sub
            if not d.is_dir():
                continue
            files = d.glob("*/*.json") if sub in LIVE_DIRS else d.glob("*.json")
            for f in files:
                if f.name.startswith("."):
                    continue
                rel = str(f.relative_to(self.run_dir))
                try:
                    st = f.stat()
                except OSError:
                    continue
                stamp = (st.st_mtime_ns, st.st_size)
                if self._seen.get(rel) == stamp:
                    now[rel] = stamp
                    continue
                data = registry.read_json(f)
                if data is None:
                    continue
                if "host" in data and (not relay or data["host"] == to_host):
                    continue  # a mirrored entry: not back where it came from
                if sub in LIVE_DIRS and not registry.pid_alive(data.get("pid", -1)):
                    continue
                now[rel] = stamp
                out.append({"op": "reg", "path": rel, "data": data})
        for rel in set(self._seen) - set(now):
            out.append({"op": "unreg", "path": rel})
        self._seen = now
        return out

    def _target(self, rel: str, host: str) -> Path | None:
        parts = Path(rel).parts
        if not parts or parts[0] not in MIRRORED_DIRS or ".." in parts:
            return None
        if parts[0] in LIVE_DIRS:
            if len(parts) != 3:
                return None
            name = parts[2] if "~" in parts[2] else f"{registry.escape(host)}~{parts[2]}"
            return self.run_dir / parts[0] / parts[1] / name
        return self.run_dir / rel if len(parts) == 2 else None

    def apply(self, msg: dict, host: str) -> None:
        target = self._target(str(msg.get("path", "")), host)
        if target is None:
            return
        if msg["op"] == "unreg":
            registry.remove(target)
            self._applied.discard(target)
            return
        data = dict(msg.get("data") or {})
        data.setdefault("host", host)  # relayed: the host it runs on
        if target.parts[-3] in LIVE_DIRS:
            data.setdefault("remote_pid", data.get("pid"))
            data["pid"] = os.getpid()  # alive while this mirror is
        registry.write_json(target, data)
        self._applied.add(target)

    def forget(self) -> None:
        for p in self._applied:
            registry.remove(p)
        self._applied.clear()


class FolderSync:
    """The files of some folders that changed since the last call, oldest first: a file
    written after others (an index after its tiles) reaches the other host after them.
    Hidden files (``.name.part`` while being written) are left out."""

    def __init__(self, folders: list[str]):
        self.folders = list(folders)
        self._seen: dict[str, tuple[int, int]] = {}

    def changes(self) -> list[str]:
        found = []
        for folder in self.folders:
            d = Path(folder)
            if not d.is_dir():
                continue
            for f in d.rglob("*"):
                if f.name.startswith(".") or not f.is_file():
                    continue
                try:
                    st = f.stat()
                except OSError:
                    continue
                stamp = (st.st_mtime_ns, st.st_size)
                if self._seen.get(str(f)) != stamp:
                    found.append((st.st_mtime_ns, str(f), stamp))
        found.sort()
        for _, path, stamp in found:
            self._seen[path] = stamp
        return [path for _, path, _ in found]


class RemotePopen:
    """A process on another host as the launcher's supervision sees a ``subprocess.Popen``:
    ``pid`` (there), ``poll``, ``wait``, ``send_signal``, ``stdout`` (its output lines).
    ``lost`` is set when its host went away: its status is then ``LOST_STATUS``."""

    LOST_STATUS = 255  # ssh's own status for a lost connection

    def __init__(self, host: RemoteHost, name: str, pid: int):
        self.host = host
        self.name = name
        self.pid = pid
        self.returncode: int | None = None
        self.lost = False
        r, self._w = os.pipe()
        self.stdout = os.fdopen(r, "rb")
        self._wlock = threading.Lock()

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.returncode is None:
            if deadline is not None and time.monotonic() > deadline:
                raise subprocess.TimeoutExpired(f"{self.host.spec.name}:{self.name}", timeout or 0)
            time.sleep(0.05)
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.returncode is None:
            self.host.chan_send({"op": "signal", "name": self.name, "sig": int(sig)})

    def _line(self, text: str) -> None:
        with self._wlock:
            if self._w >= 0:
                try:
                    os.write(self._w, text.encode())
                except OSError:
                    pass

    def _ended(self, rc: int, lost: bool = False) -> None:
        with self._wlock:
            if self._w >= 0:
                os.close(self._w)
                self._w = -1
        self.lost = lost
        self.returncode = rc


class RemoteHost:
    """One host's agent over ssh, as the launcher drives it. ``connect()`` starts the agent
    (raises ``HostError``), ``start(...)`` a process there (-> ``RemotePopen``),
    ``signal_all(sig)``, ``close()``; ``lost`` says the connection went away (every process
    there then reads as ended, ``RemotePopen.lost``) and ``connect()`` may be called again."""

    def __init__(
        self,
        spec: HostSpec,
        run_dir: Path,
        run_name: str,
        keys_dir: Path | None,
        stop_timeout: tuple[float, float],
        say,
        lost_after: float = LOST_AFTER_S,
    ):
        self.spec = spec
        self.lost_after = lost_after
        self.run_dir = Path(run_dir)
        self.run_name = run_name
        self.keys_dir = keys_dir
        self.stop_timeout = stop_timeout
        self.say = say
        self.info: dict = {}
        self.lost = True
        self.ssh: subprocess.Popen | None = None
        self.chan: Channel | None = None
        self.procs: dict[str, RemotePopen] = {}
        self._answers: dict[str, dict] = {}
        self._answered = threading.Condition()
        self._closing = False
        self.mirror = RegistryMirror(self.run_dir)
        self._errors: list[str] = []

    def chan_send(self, msg: dict) -> bool:
        return self.chan is not None and self.chan.send(msg)

    def connect(self, timeout: float = 60.0) -> None:
        from .node import set_parent_death_signal

        argv = self.spec.ssh_argv(self.lost_after)
        self.ssh = ssh = subprocess.Popen(
            argv,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            start_new_session=True,  # a Ctrl-C at the launcher's terminal is the launcher's
            # the launcher killed (even by SIGKILL): ssh goes, the agent sees the channel end
            preexec_fn=lambda: set_parent_death_signal(signal.SIGTERM),
        )
        assert ssh.stdin is not None and ssh.stdout is not None and ssh.stderr is not None
        self.chan = Channel(ssh.stdout, ssh.stdin)
        self._answers.clear()
        self.lost = False
        self.mirror = RegistryMirror(self.run_dir)
        self._errors = []
        threading.Thread(target=self._read_stderr, args=(ssh.stderr,), daemon=True).start()
        threading.Thread(target=self._read, daemon=True).start()
        keys = {}
        if self.keys_dir is not None:
            for f in sorted(Path(self.keys_dir).rglob("*")):
                if f.is_file():
                    keys[str(f.relative_to(self.keys_dir))] = encode_file(f)
        self.chan.send(
            {
                "op": "hello",
                "run": self.run_name,
                "host": _this_host(),
                "keys": keys,
                "launch": registry.launch_info(self.run_dir),
                "stop_timeout": list(self.stop_timeout),
                "lost_after": self.lost_after,
            }
        )
        ready = self._answer("ready", timeout)
        if ready is None:
            self._drop()
            why = "; ".join(self._errors[-3:]) or "no answer"
            raise HostError(
                f"host {self.spec.name!r} ({' '.join(argv[:-1])}): its agent did not start "
                f"within {timeout:.0f} s: {why}"
            )
        self.info = ready
        threading.Thread(target=self._pump, daemon=True).start()

    def _answer(self, key: str, timeout: float) -> dict | None:
        deadline = time.monotonic() + timeout
        with self._answered:
            while key not in self._answers:
                left = deadline - time.monotonic()
                if left <= 0 or self.lost:
                    return None
                self._answered.wait(min(left, 0.2))
            return self._answers.pop(key)

    def _read_stderr(self, stream) -> None:
        for raw in iter(stream.readline, b""):
            line = raw.decode(errors="replace").rstrip()
            if line:
                self._errors.append(line)
                self.say(self.spec.name, line)

    def _read(self) -> None:
        chan = self.chan
        assert chan is not None
        while True:
            msg = chan.recv()
            if msg is None or chan is not self.chan:
                break  # the end, or an old connection's last words
            op = msg["op"]
            if op == "out" and msg.get("name") in self.procs:
                self.procs[msg["name"]]._line(str(msg.get("line", "")))
            elif op == "exit" and msg.get("name") in self.procs:
                self.procs[msg["name"]]._ended(int(msg.get("rc", 1)), bool(msg.get("lost")))
            elif op in ("reg", "unreg"):
                self.mirror.apply(msg, self.spec.name)
            elif op in ("ready", "started", "failed", "error"):
                key = op if op in ("ready", "error") else f"start:{msg.get('name')}"
                with self._answered:
                    self._answers[key] = msg
                    self._answered.notify_all()
        self._drop(chan)

    def _pump(self) -> None:
        chan = self.chan
        assert chan is not None
        next_ping = 0.0
        sync = FolderSync(self.spec.sync)  # a new connection: everything again
        while chan is self.chan and not self.lost:
            for change in self.mirror.changes(to_host=self.spec.name, relay=True):
                chan.send(change)
            for path in sync.changes():
                try:
                    data = encode_file(Path(path))
                    mtime = Path(path).stat().st_mtime
                except OSError:
                    continue  # gone meanwhile
                chan.send({"op": "file", "path": path, "data": data, "mtime": mtime})
            now = time.monotonic()
            if now >= next_ping:
                chan.send({"op": "ping"})
                next_ping = now + PING_S
            if now - chan.last_heard > self.lost_after:
                self.say(self.spec.name, f"no word from the agent for {self.lost_after:g} s")
                self._drop(chan)
                return
            time.sleep(0.2)

    def _drop(self, chan: Channel | None = None) -> None:
        """The connection is gone (or given up): every process there reads as ended.
        ``chan``: only if that is still the connection (an old one's reader ends late)."""
        if self.lost or (chan is not None and chan is not self.chan):
            return
        self.lost = True
        if not self._closing:
            self.say(self.spec.name, "connection lost")
        if self.ssh is not None and self.ssh.poll() is None:
            self.ssh.kill()
        for p in list(self.procs.values()):
            if p.returncode is None:
                p._ended(RemotePopen.LOST_STATUS, lost=True)
        self.mirror.forget()
        with self._answered:
            self._answered.notify_all()

    def start(
        self,
        name: str,
        argv: list[str],
        env: dict,
        cwd: str | None,
        nice: int,
        files: dict[str, str] | None = None,
    ) -> RemotePopen:
        """Start ``argv`` there (``ADDRESS_MARK``, ``PYTHON_MARK``, ``FILES_MARK`` filled in by
        the agent; ``files`` as ``ship_files`` makes them); raises ``HostError``."""
        if self.lost:
            raise HostError(f"host {self.spec.name!r}: not connected")
        self.chan_send(
            {
                "op": "start",
                "name": name,
                "argv": argv,
                "env": env,
                "cwd": cwd,
                "nice": nice,
                "files": files or {},
            }
        )
        ans = self._answer(f"start:{name}", 30.0)
        if ans is None or ans["op"] != "started":
            why = ans.get("error") if ans else "no answer (connection lost?)"
            raise HostError(f"host {self.spec.name!r}: cannot start {name}: {why}")
        p = RemotePopen(self, name, int(ans["pid"]))
        self.procs[name] = p
        return p

    def signal_all(self, sig: int) -> None:
        if not self.lost:
            self.chan_send({"op": "signal", "name": None, "sig": int(sig)})

    def close(self, timeout: float = 10.0) -> None:
        """Tell the agent to stop what is left and end; wait ``timeout`` s for ssh to exit."""
        self._closing = True
        if self.ssh is None:
            return
        if not self.lost:
            self.chan_send({"op": "bye"})
        try:
            self.ssh.wait(timeout)
        except Exception:
            self.ssh.kill()
            self.ssh.wait(5)
        self._drop()


def _this_host() -> str:
    import socket

    return socket.gethostname()
