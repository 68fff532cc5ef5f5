"""``regolab``: launch, introspect, record and replay a running system.

regolab launch FILE.toml [name=value ...] [--set node.param=value] [--run-dir DIR] [--check]
regolab nodes | topics                  the running system (newest launch, or --run-dir or
                                        $REGOLAB_RUN_DIR)
regolab echo TOPIC [-n N] [--arrays]    headers and array summaries
regolab hz TOPIC [--window S] [-n N]    message rate
regolab call SERVICE '{"json": 1}'      request/reply
regolab record -o FILE.mcap [TOPIC ...] record (every topic if none), Ctrl-C to end
regolab play FILE.mcap [--rate X]       republish a record
regolab keys DIR                        CURVE keys for tcp topics between hosts

An application hands ``main`` its own subcommands (``commands``) and the view channels of
its records (``views``): nodes/cli.py, the ``regolab`` script, adds ``regolab match``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import sys
import time
from collections.abc import Callable, Mapping

from . import registry


def _run_dir(a):
    return registry.resolve_run_dir(a.run_dir, discover=True)


def _age(t):
    if not t:
        return "-"
    dt = time.time() - t
    return f"{dt:.1f}s ago"


def cmd_nodes(a) -> int:
    rd = _run_dir(a)
    rows = registry.nodes(rd)
    print(f"run dir {rd}")
    here = socket.gethostname()
    print(
        f"{'node':<20} {'host':<12} {'pid':>7} {'state':<10} {'alive':<5} {'uptime':>9} "
        f"{'heartbeat':>12}"
    )
    for n in rows:
        state = n.get("state", "?")
        alive = "yes" if n["alive"] else "no"
        beat = _age(n.get("time")) if n.get("kind") != "command" else "-"
        print(
            f"{n.get('node', '?'):<20} {n.get('host', here):<12} {n.get('pid', 0):>7} "
            f"{state:<10} {alive:<5} {n.get('uptime_s', 0):>8.1f}s {beat:>12}"
        )
    return 0


def cmd_topics(a) -> int:
    rd = _run_dir(a)
    stats: dict[str, dict] = {}
    for n in registry.nodes(rd):
        if not n["alive"]:
            continue
        for t in n.get("topics", []):
            if t.get("direction") == "out":
                s = stats.setdefault(
                    t["topic"], {"rate": 0.0, "types": set(), "pubs": [], "subs": []}
                )
                s["rate"] += t.get("rate_hz", 0.0)
                s["types"].update(t.get("types", []))
                s["pubs"].append(n["node"])
            else:
                s = stats.setdefault(
                    t["topic"], {"rate": 0.0, "types": set(), "pubs": [], "subs": []}
                )
                s["subs"].append(n["node"])
    names = sorted(
        set(registry.topics(rd)) | set(stats) | set(registry.launch_info(rd).get("topics", {}))
    )
    print(f"run dir {rd}")
    print(f"{'topic':<26} {'policy':<9} {'type':<22} {'rate Hz':>8}  publishers -> subscribers")
    for t in names:
        s = stats.get(t, {"rate": 0.0, "types": set(), "pubs": [], "subs": []})
        types = set(s["types"])
        for p in registry.publishers(rd, t):
            types.update(p.get("types", []))
        print(
            f"{t:<26} {registry.topic_policy(rd, t) or '-':<9} "
            f"{','.join(sorted(types)) or '-':<22} "
            f"{s['rate']:>8.2f}  {','.join(s['pubs']) or '-'} -> {','.join(s['subs']) or '-'}"
        )
        if getattr(a, "endpoints", False):
            for p in registry.publishers(rd, t):
                key = f"  server key {p['server_key']}" if p.get("server_key") else ""
                print(f"    {p.get('node', '?')}: {p.get('endpoint')}{key}")
    return 0


def _summary(msg, arrays: bool) -> str:
    h = msg.header
    out = {
        "type": msg.type,
        "v": h.version,
        "seq": h.seq,
        "source": h.source,
        "frame_id": h.frame_id,
        "sim_time": h.sim_time,
        "age_ms": round((time.monotonic_ns() - h.mono_ns) / 1e6, 3),
        "fields": msg.fields,
    }
    text = json.dumps(out, default=str)
    for k, v in msg.arrays.items():
        line = f"\n  {k}: {v.dtype}{list(v.shape)}"
        if v.size and v.dtype.kind in "fiub":
            import numpy as np

            f = v.astype(np.float64) if v.dtype.kind == "b" else v
            fin = f[np.isfinite(f)] if v.dtype.kind == "f" else f
            if fin.size:
                line += f" min {fin.min():.6g} max {fin.max():.6g} mean {fin.mean():.6g}"
            if v.dtype.kind == "f":
                line += f" nan {int(np.isnan(v).sum())}"
        if arrays:
            line += "\n" + str(v)
        text += line
    return text


def _refuse_work(rd, topic, take: bool) -> bool:
    if registry.topic_policy(rd, topic) == "work" and not take:
        print(
            f"{topic} is a work topic: a subscriber takes messages away from the replicas; "
            f"give --take to do it anyway",
            file=sys.stderr,
        )
        return True
    return False


def cmd_echo(a) -> int:
    from messages import DecodeError

    if _refuse_work(_run_dir(a), a.topic, a.take):
        return 2
    sub = _subscriber(a, "echo")
    n = 0
    try:
        while a.n <= 0 or n < a.n:
            try:
                frames = sub.recv_frames(timeout=a.timeout if a.timeout > 0 else None)
                if frames is None:
                    print(f"no message on {a.topic} within {a.timeout} s", file=sys.stderr)
                    return 1
                msg = sub.decode(frames)
            except DecodeError as e:
                print(f"bad message: {e}", file=sys.stderr)
                continue
            print(_summary(msg, a.arrays), flush=True)
            n += 1
    finally:
        sub.close()
    return 0


def _subscriber(a, name: str):
    """The subscriber of ``a.topic``: its publishers in the run dir, or ``--endpoint`` (a
    publisher on another host, with ``--server-key`` and ``--keys`` for CURVE)."""
    from .transport import Subscriber

    rd = _run_dir(a)
    # a run across hosts has its CURVE keys in its run dir (the launcher made them)
    keys = a.keys or os.environ.get("REGOLAB_KEYS") or None
    if keys is None and (rd / "keys" / "client.key_secret").is_file():
        keys = str(rd / "keys")
    return Subscriber(
        rd,
        a.topic,
        a.policy,
        node=name,
        endpoint=a.endpoint,
        server_key=a.server_key,
        keys=keys,
        register=a.endpoint is None,
    )


def cmd_hz(a) -> int:
    from messages import DecodeError

    if _refuse_work(_run_dir(a), a.topic, a.take):
        return 2
    sub = _subscriber(a, "hz")
    stamps: list[float] = []
    last_print = time.monotonic()
    reports = 0
    try:
        while a.n <= 0 or reports < a.n:
            try:
                frames = sub.recv_frames(timeout=0.1)
            except DecodeError:
                frames = True  # a message all the same: hz counts arrivals
            now = time.monotonic()
            if frames is not None:
                stamps.append(now)
            stamps = [s for s in stamps if now - s <= a.window]
            if now - last_print >= 1.0:
                rate = (len(stamps) - 1) / (stamps[-1] - stamps[0]) if len(stamps) > 1 else 0.0
                print(
                    f"{a.topic}: {rate:.2f} Hz over {len(stamps)} message(s), gaps {sub.gaps}",
                    flush=True,
                )
                last_print = now
                reports += 1
    finally:
        sub.close()
    return 0


def cmd_call(a) -> int:
    from .services import ServiceError, call

    try:
        body = json.loads(a.json) if a.json else {}
    except json.JSONDecodeError as e:
        print(f"regolab call: request is not JSON: {e}", file=sys.stderr)
        return 2
    try:
        print(json.dumps(call(a.run_dir, a.service, body, a.timeout)))
    except ServiceError as e:
        print(f"regolab call: {e}", file=sys.stderr)
        return 1
    return 0


def cmd_record(a) -> int:
    from .record import main as record_main

    params = {"path": a.output, "topics": a.topics, "views": a.views}
    argv = ["--name", a.name, "--params-json", json.dumps(params)]
    argv += ["--run-dir", str(_run_dir(a))]
    return record_main(argv)


def cmd_play(a) -> int:
    from .record import play

    def on_term(*_):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)
    try:
        play(a.file, a.run_dir, a.rate, a.topics or None)
    except KeyboardInterrupt:
        return 130
    return 0


def cmd_keys(a) -> int:
    from .keys import make_keys

    for line in make_keys(a.dir, force=a.force):
        print(line)
    return 0


def _remote_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--endpoint",
        default=None,
        help="connect to this publisher (tcp://HOST:PORT) instead of the run's",
    )
    p.add_argument(
        "--server-key",
        default=None,
        help="its CURVE public key (`regolab topics --endpoints` shows it)",
    )
    p.add_argument("--keys", default=None, help="CURVE keys directory (regolab keys DIR)")
    p.add_argument("--policy", default=None, help="the topic's policy when it cannot be looked up")


def _glued(argv: list[str], option: str) -> list[str]:
    """``argv`` with ``OPTION KEY`` written ``OPTION=KEY`` where KEY has a Z85 key's 40
    characters: such a key can begin with '-', which argparse takes for another option."""
    out = list(argv)
    for i in range(len(out) - 2, -1, -1):
        if out[i] == option and len(out[i + 1]) == 40:
            out[i : i + 2] = [f"{option}={out[i + 1]}"]
    return out


Command = tuple[str, Callable[[list[str]], int]]  # (help, main(argv) -> exit status)


def main(
    argv: list[str] | None = None, commands: Mapping[str, Command] | None = None, views: str = ""
) -> int:
    """``regolab`` with the runtime's subcommands and ``commands`` (name -> (help, main)),
    each of which takes the rest of the command line; ``views``: the module of the view
    channels that ``regolab record`` writes by default (``nodes.runtime.record``)."""
    try:
        return _main(argv, commands, views)
    except registry.RunRootError as e:  # the folder, its owner and mode, and what to do
        print(f"regolab: {e}", file=sys.stderr)
        return 2


def _main(argv: list[str] | None, commands: Mapping[str, Command] | None, views: str) -> int:
    commands = dict(commands or {})
    argv = sys.argv[1:] if argv is None else list(argv)
    passed_on = {"launch", *commands}
    if len(argv) >= 3 and argv[0] == "--run-dir" and argv[2] in passed_on:
        argv = [argv[2], "--run-dir", argv[1], *argv[3:]] if argv[2] == "launch" else argv[2:]
    if argv and argv[0] == "launch":
        from .launch import main as launch_main

        return launch_main(argv[1:])
    if argv and argv[0] in commands:
        return commands[argv[0]][1](argv[1:])
    ap = argparse.ArgumentParser(
        prog="regolab", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--run-dir", default=None, help="the run to talk to (default: newest live launch)"
    )
    sp = ap.add_subparsers(dest="cmd", required=True)
    sp.add_parser("launch", help="start a launch file (regolab launch -h)")
    for name, (text, _) in commands.items():
        sp.add_parser(name, help=text)
    sp.add_parser("nodes", help="nodes: pid, state, heartbeat")
    p = sp.add_parser("topics", help="topics: policy, type, rate")
    p.add_argument(
        "--endpoints",
        action="store_true",
        help="also each publisher's endpoint and CURVE key (for subscribers on other hosts)",
    )
    p = sp.add_parser("echo", help="print messages of a topic")
    p.add_argument("topic")
    p.add_argument("-n", type=int, default=0, help="stop after N messages")
    p.add_argument("--timeout", type=float, default=0, help="give up after S s without a message")
    p.add_argument("--arrays", action="store_true", help="print array contents too")
    p.add_argument(
        "--take", action="store_true", help="on a work topic: take messages from the replicas"
    )
    _remote_options(p)
    p = sp.add_parser("hz", help="message rate of a topic")
    p.add_argument("topic")
    p.add_argument("--window", type=float, default=5.0)
    p.add_argument("-n", type=int, default=0, help="stop after N reports")
    p.add_argument(
        "--take", action="store_true", help="on a work topic: take messages from the replicas"
    )
    _remote_options(p)
    p = sp.add_parser("call", help="call a service")
    p.add_argument("service")
    p.add_argument("json", nargs="?", default="{}")
    p.add_argument("--timeout", type=float, default=10.0)
    p = sp.add_parser("record", help="record topics to MCAP")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("topics", nargs="*")
    p.add_argument("--name", default="record")
    p.add_argument(
        "--views",
        default=views,
        help=f"the module of the view channels ('' for none; default {views or 'none'!r})",
    )
    p = sp.add_parser("play", help="republish an MCAP record")
    p.add_argument("file")
    p.add_argument("--rate", type=float, default=1.0, help="0: as fast as possible")
    p.add_argument("--topics", nargs="*", default=None)
    p = sp.add_parser("keys", help="make CURVE keys")
    p.add_argument("dir")
    p.add_argument("--force", action="store_true")
    a = ap.parse_args(_glued(argv, "--server-key"))
    return {
        "nodes": cmd_nodes,
        "topics": cmd_topics,
        "echo": cmd_echo,
        "hz": cmd_hz,
        "call": cmd_call,
        "record": cmd_record,
        "play": cmd_play,
        "keys": cmd_keys,
    }[a.cmd](a)


if __name__ == "__main__":
    sys.exit(main())
