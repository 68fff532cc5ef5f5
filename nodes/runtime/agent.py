"""The launcher's agent on another host: ``python -m nodes.runtime.agent``, started over ssh
by the launcher (``nodes/runtime/hosts.py`` has the protocol), its standard input and output
the ssh channel.

It makes this host's run directory (under this host's ``/tmp/regolab-<uid>``), writes the
run's CURVE keys there, starts the processes the launcher asks for (each in a process group
of its own, with ``PR_SET_PDEATHSIG``, and ``REGOLAB_PARENT_PID`` its own pid), relays their
output and exit status, and mirrors the run directory both ways. When the channel ends or is
silent for the run's ``host_timeout`` (the launcher gone, the connection cut), it stops every
process within the run's ``stop_timeout`` (SIGINT, SIGTERM, SIGKILL) and removes its run
directory: nothing of the run is left on this host.
"""

from __future__ import annotations

import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from . import hosts, registry, shm
from .atomic import replaced_when_complete, write_bytes
from .node import set_parent_death_signal
from .sched import set_nice


def _child_setup(nice: int) -> None:
    set_parent_death_signal(signal.SIGTERM)
    if nice:
        set_nice(nice)  # a raised priority needs root here too: the default then


class Agent:
    def __init__(self, chan: hosts.Channel):
        self.chan = chan
        self.procs: dict[str, subprocess.Popen] = {}
        self.lock = threading.Lock()
        self.run_dir: Path | None = None
        self.mirror: hosts.RegistryMirror | None = None
        self.peer = "launcher"
        self.stop_timeout = (5.0, 3.0)
        self.lost_after = hosts.LOST_AFTER_S
        self.env: dict[str, str] = {}
        self.done = threading.Event()

    # -- requests -------------------------------------------------------------------------

    def hello(self, msg: dict) -> None:
        self.peer = str(msg.get("host") or "launcher")
        self.lost_after = float(msg.get("lost_after", hosts.LOST_AFTER_S))
        self.stop_timeout = tuple(float(x) for x in msg.get("stop_timeout", (5, 3)))[:2]  # type: ignore[assignment]
        run_dir = registry.root_dir() / f"remote-{registry.escape(str(msg['run']))}"
        run_dir.mkdir(parents=True, exist_ok=True)
        keys = run_dir / "keys"
        for rel, text in (msg.get("keys") or {}).items():
            path = keys / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(hosts.decode_file(text))
            if rel.endswith("_secret"):
                os.chmod(path, 0o600)
        if msg.get("launch"):
            registry.write_json(run_dir / "launch.json", msg["launch"])
        self.run_dir = run_dir
        self.mirror = hosts.RegistryMirror(run_dir)
        conn = os.environ.get("SSH_CONNECTION", "").split()
        cwd = os.getcwd()
        self.env = {
            "REGOLAB_RUN_DIR": str(run_dir),
            "REGOLAB_PARENT_PID": str(os.getpid()),
            "PYTHONPATH": cwd,
            "PYTHONUNBUFFERED": "1",
            "REGOLAB_LAUNCHED": "1",
        }
        if keys.is_dir():
            self.env["REGOLAB_KEYS"] = str(keys)
        self.address = conn[2] if len(conn) == 4 else "127.0.0.1"
        self.chan.send(
            {
                "op": "ready",
                "run_dir": str(run_dir),
                "pid": os.getpid(),
                "cwd": cwd,
                "python": sys.executable,
                "address": self.address,  # this host's, as the launcher reached it
                "peer_address": conn[0] if len(conn) == 4 else "",  # the launcher's
            }
        )
        threading.Thread(target=self._mirror_loop, daemon=True).start()

    def start(self, msg: dict) -> None:
        name = str(msg["name"])
        assert self.run_dir is not None
        files = self.run_dir / "files"
        for rel, text in (msg.get("files") or {}).items():
            path = files / rel
            if ".." in Path(rel).parts:
                raise ValueError(f"{name}: file {rel!r} is outside the run's folder")
            write_bytes(path, hosts.decode_file(text))
        argv = [
            str(a).replace(hosts.ADDRESS_MARK, self.address).replace(hosts.FILES_MARK, str(files))
            for a in msg["argv"]
        ]
        if argv and argv[0] == hosts.PYTHON_MARK:
            argv[0] = sys.executable
        env = dict(os.environ)
        env.update({str(k): str(v) for k, v in (msg.get("env") or {}).items()})
        env.update(self.env)
        nice = int(msg.get("nice", 0))
        try:
            p = subprocess.Popen(
                argv,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                env=env,
                cwd=msg.get("cwd") or None,
                process_group=0,
                preexec_fn=lambda: _child_setup(nice),
            )
        except OSError as e:
            self.chan.send({"op": "failed", "name": name, "error": f"{argv[0]}: {e.strerror}"})
            return
        with self.lock:
            self.procs[name] = p
        self.chan.send({"op": "started", "name": name, "pid": p.pid})
        threading.Thread(target=self._relay, args=(name, p), daemon=True).start()

    def receive_file(self, msg: dict) -> None:
        """A file of a folder the launcher syncs to this host: at the same path (a relative
        one under this checkout), written under a temporary name, then renamed, with the
        launcher's modification time (whether it is of this run is told by the launcher's
        clock, as on its host)."""
        path = Path(str(msg["path"]))
        if ".." in path.parts:
            self.chan.send({"op": "error", "request": "file", "error": f"{path}: has '..'"})
            return
        try:
            with replaced_when_complete(path) as tmp:
                tmp.write_bytes(hosts.decode_file(str(msg["data"])))
                if "mtime" in msg:
                    os.utime(tmp, (float(msg["mtime"]), float(msg["mtime"])))
        except OSError as e:
            self.chan.send({"op": "error", "request": "file", "error": f"{path}: {e}"})

    def signal(self, msg: dict) -> None:
        sig = int(msg["sig"])
        with self.lock:
            targets = [
                p
                for n, p in self.procs.items()
                if msg.get("name") in (None, n) and p.poll() is None
            ]
        for p in targets:
            try:
                os.killpg(p.pid, sig)
            except (ProcessLookupError, PermissionError):
                pass

    # -- threads --------------------------------------------------------------------------

    def _relay(self, name: str, p: subprocess.Popen) -> None:
        assert p.stdout is not None
        for raw in iter(p.stdout.readline, b""):
            self.chan.send({"op": "out", "name": name, "line": raw.decode(errors="replace")})
        p.stdout.close()
        rc = p.wait()
        # stopped because the launcher went silent: not the node's own end (it runs again)
        self.chan.send({"op": "exit", "name": name, "rc": rc, "lost": self.done.is_set()})

    def _mirror_loop(self) -> None:
        next_ping = 0.0
        while not self.done.is_set():
            assert self.mirror is not None
            for change in self.mirror.changes():
                self.chan.send(change)
            now = time.monotonic()
            if now >= next_ping:
                self.chan.send({"op": "ping"})
                next_ping = now + hosts.PING_S
            if now - self.chan.last_heard > self.lost_after:
                print(
                    f"agent: nothing from the launcher for {self.lost_after:g} s: stopping",
                    file=sys.stderr,
                )
                self.done.set()
                return
            time.sleep(0.2)

    # -- the end --------------------------------------------------------------------------

    def stop_all(self) -> None:
        """SIGINT, then SIGTERM, then SIGKILL, each after its share of ``stop_timeout``."""
        for sig, wait in (
            (signal.SIGINT, self.stop_timeout[0]),
            (signal.SIGTERM, self.stop_timeout[1]),
            (signal.SIGKILL, 2.0),
        ):
            with self.lock:
                alive = [p for p in self.procs.values() if p.poll() is None]
            if not alive:
                break
            for p in alive:
                try:
                    os.killpg(p.pid, sig)
                except (ProcessLookupError, PermissionError):
                    pass
            deadline = time.monotonic() + wait
            while time.monotonic() < deadline and any(p.poll() is None for p in alive):
                time.sleep(0.05)
        with self.lock:
            for p in self.procs.values():
                try:  # what a process left in its group
                    os.killpg(p.pid, signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    pass

    def cleanup(self) -> None:
        if self.mirror is not None:
            self.mirror.forget()
        if self.run_dir is not None:
            shm.remove_segments(self.run_dir)
            shutil.rmtree(self.run_dir, ignore_errors=True)

    def _read(self, inbox: queue.Queue) -> None:
        while True:
            msg = self.chan.recv()
            inbox.put(msg)
            if msg is None:
                return

    def serve(self) -> int:
        handlers = {"hello": self.hello, "start": self.start, "signal": self.signal}
        # a reader thread, so that a silent channel or a signal ends the loop too
        inbox: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, args=(inbox,), daemon=True).start()
        while not self.done.is_set():
            try:
                msg = inbox.get(timeout=0.2)
            except queue.Empty:
                continue
            if msg is None or msg["op"] == "bye":
                break
            op = msg["op"]
            if op in handlers:
                try:
                    handlers[op](msg)
                except (KeyError, ValueError, TypeError, OSError) as e:
                    self.chan.send(
                        {"op": "error", "request": op, "error": f"{type(e).__name__}: {e}"}
                    )
            elif op in ("reg", "unreg") and self.mirror is not None:
                self.mirror.apply(msg, self.peer)
            elif op == "file":
                self.receive_file(msg)
        self.done.set()
        self.stop_all()
        self.cleanup()
        return 0


def main() -> int:
    # the channel is stdout: nothing else may write there
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    agent = Agent(hosts.Channel(sys.stdin.buffer, out))
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        # sshd's SIGHUP on a lost connection, or a stop: end the same way as at EOF
        signal.signal(sig, lambda s, f: agent.done.set())
    rc = agent.serve()
    # not a normal exit: its reader thread may still block on stdin, which the interpreter's
    # shutdown would then wait for
    os._exit(rc)


if __name__ == "__main__":
    main()
