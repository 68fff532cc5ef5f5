"""Run inside namespace A by the tests: connect to host B's agent (``nodes.runtime.hosts``),
start the processes given, print what happens as lines, and stay until killed.

``python drive_host.py SPEC.json``; SPEC: ``{"host": {HostSpec fields}, "run_dir": DIR,
"stop_timeout": [s, s], "lost_after": s, "procs": {name: argv}}``. Lines: ``started NAME
PID``, ``out NAME LINE``, ``ended NAME STATUS lost|exited``.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from nodes.runtime import hosts  # noqa: E402


def main() -> None:
    spec = json.loads(Path(sys.argv[1]).read_text())
    run_dir = Path(spec["run_dir"])
    run_dir.mkdir(parents=True, exist_ok=True)
    host = hosts.RemoteHost(
        hosts.HostSpec(**spec["host"]),
        run_dir,
        run_dir.name,
        None,
        tuple(spec["stop_timeout"]),
        lambda name, line: print(f"say {name} {line.rstrip()}", flush=True),
        spec.get("lost_after", hosts.LOST_AFTER_S),
    )
    host.connect()
    procs = {}
    for name, argv in spec["procs"].items():
        p = procs[name] = host.start(name, argv, {}, None, 0)
        print(f"started {name} {p.pid}", flush=True)

        def relay(name=name, p=p):
            for raw in iter(p.stdout.readline, b""):
                print(f"out {name} {raw.decode().rstrip()}", flush=True)

        threading.Thread(target=relay, daemon=True).start()
    while True:
        for name, p in list(procs.items()):
            if p.poll() is not None:
                print(f"ended {name} {p.returncode} {'lost' if p.lost else 'exited'}", flush=True)
                del procs[name]
        time.sleep(0.05)


if __name__ == "__main__":
    main()
