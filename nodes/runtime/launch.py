"""The launcher: ``regolab launch FILE.toml [name=value ...] [--set node.param=value ...]``.

Launch file (TOML)::

    keys = "${out}/keys"        # optional: CURVE keys for non-loopback tcp topics
    insecure = false            # true allows non-loopback tcp without keys
    ready_timeout = 60          # s, default for every process
    stop_timeout = [5, 3]       # s after SIGINT, then after SIGTERM, before SIGKILL
    stall_timeout = 300         # s a node may wait without progress (watchdog.py); 0 = off

    [args]                      # defaults; `name=value` on the command line overrides (typed)
    out = "out/run"
    can_port = 18881

    [topics]                    # topic -> policy, or a table {policy, bind, hwm}
    "camera/frames" = "lossless"
    "stereo/pairs" = "work"
    "lander/images" = {policy = "latest", bind = "tcp://0.0.0.0:*"}

    [[node]]                    # a regolab node
    name = "stereo"
    module = "nodes.stereo"
    replicas = 2                # names stereo.0, stereo.1
    respawn = true              # restart after a non-zero exit, backoff 0.5 s .. 30 s
    required = false            # its exit ends the run (with its status)
    nice = 5                    # scheduling priority (-20 first .. 19 last; below 0 needs root)
    enabled = "${viewer}"       # false: the block is left out (default true)
    provides = ["match"]        # services it serves; `requires` = services it calls
    params = {calibration = "${out}/setup/calibration.json"}
    inputs = {pairs = "stereo/pairs"}
    outputs = {depth = "stereo/depth"}

    [[node]]                    # any other program
    name = "can"
    command = ["python", "-m", "can_remote", "-p", "${can_port}", "-i", "virtual", "-c", "0"]
    ready_tcp = "127.0.0.1:${can_port}"     # ready once the port accepts

    [[include]]                 # another launch file's nodes (all, or these), after this file's
    file = "pel_scan.toml"      # relative to this file
    nodes = ["fusion", "stereo"]

An included file adds its ``[args]`` and ``[topics]`` that this file does not declare (this
file's values win, and command-line overrides reach the included nodes too).

``${arg}`` alone in a string is replaced by the typed value, inside a longer string by its
text. Everything is checked before any process starts (``LaunchError`` names file and key).
"""

from __future__ import annotations

import ast
import importlib
import importlib.util
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from . import registry, shm, watchdog
from .params import ParamError, parse_text, resolve

PROJECT_ROOT = Path(__file__).resolve().parents[2]
_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)\}")
_TOP_KEYS = {
    "args",
    "topics",
    "node",
    "include",
    "keys",
    "insecure",
    "ready_timeout",
    "stop_timeout",
    "run_dir",
    "stall_timeout",
}
_NODE_KEYS = {
    "name",
    "module",
    "command",
    "params",
    "inputs",
    "outputs",
    "replicas",
    "respawn",
    "respawn_max",
    "required",
    "ready_tcp",
    "ready_timeout",
    "provides",
    "requires",
    "env",
    "cwd",
    "host",
    "nice",
    "enabled",
}
RECORDER = "nodes.runtime.record"
_ORIGIN = "\0included from"  # marks a node block taken from an included file


class LaunchError(ValueError):
    """A launch file or its overrides are wrong; the text names the file and the key."""


@dataclass
class ProcSpec:
    name: str
    group: str  # the [[node]] name (replicas share it)
    argv: list[str]
    kind: str  # "node" | "command"
    required: bool = False
    respawn: bool = False
    respawn_max: int = 10
    ready_tcp: tuple[str, int] | None = None
    ready_timeout: float = 60.0
    env: dict = field(default_factory=dict)
    cwd: str | None = None
    nice: int = 0  # scheduling priority, -20 (first) .. 19 (last)


@dataclass
class LaunchSpec:
    path: Path
    args: dict
    topics: dict  # topic -> {"policy", "bind"?, "hwm"?}
    procs: list[ProcSpec]
    keys: str | None
    insecure: bool
    stop_timeout: tuple[float, float]
    run_dir: str | None
    stall_timeout: float = 0.0  # s without progress of a node with work; 0 = no watchdog


# --- loading and validation -------------------------------------------------------------------


def _substitute(value: Any, args: dict, where: str) -> Any:
    if isinstance(value, str):
        m = _VAR.fullmatch(value)
        if m:
            if m.group(1) not in args:
                raise LaunchError(
                    f"{where}: unknown argument ${{{m.group(1)}}} (declare it in [args])"
                )
            return args[m.group(1)]

        def text(mm):
            if mm.group(1) not in args:
                raise LaunchError(
                    f"{where}: unknown argument ${{{mm.group(1)}}} (declare it in [args])"
                )
            return str(args[mm.group(1)])

        return _VAR.sub(text, value)
    if isinstance(value, list):
        return [_substitute(v, args, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, dict):
        return {k: _substitute(v, args, f"{where}.{k}") for k, v in value.items()}
    return value


def _toml_value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def find_params(module: str) -> dict | None:
    """The PARAMS of a node module: in the module, its ``node`` submodule, or its
    ``__main__`` when that one only runs ``main()`` under ``if __name__ == "__main__"``."""
    mod = importlib.import_module(module)
    if isinstance(getattr(mod, "PARAMS", None), dict):
        return mod.PARAMS
    for sub in ("node", "__main__"):
        spec = importlib.util.find_spec(f"{module}.{sub}") if hasattr(mod, "__path__") else None
        if spec is None or not spec.origin:
            continue
        if sub == "__main__":
            try:
                tree = ast.parse(Path(spec.origin).read_text())
            except (OSError, SyntaxError):
                continue
            # importing a __main__ with top-level code would start the node
            if any(isinstance(n, ast.Expr) and isinstance(n.value, ast.Call) for n in tree.body):
                continue
        sm = importlib.import_module(f"{module}.{sub}")
        if isinstance(getattr(sm, "PARAMS", None), dict):
            return sm.PARAMS
    return None


def _ensure_import_path() -> None:
    for p in (str(PROJECT_ROOT), os.getcwd()):
        if p not in sys.path:
            sys.path.insert(0, p)
    for p in os.environ.get("PYTHONPATH", "").split(os.pathsep):
        if p and p not in sys.path:
            sys.path.append(p)


def _read(path: Path, stack: tuple = ()) -> dict:
    """The TOML of a launch file with its ``[[include]]`` entries expanded (recursively):
    each one adds the included file's ``[args]`` defaults and ``[topics]`` that this file
    does not declare itself (this file's win), and its ``[[node]]`` blocks (all, or those
    named in ``nodes``, in the included file's order) after this file's own nodes; an
    included node without ``ready_timeout`` keeps its file's top-level one. Substitution
    happens later, with the arguments of the file given to ``load``."""
    f = str(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as e:
        raise LaunchError(f"{f}: cannot read: {e.strerror}") from None
    except tomllib.TOMLDecodeError as e:
        raise LaunchError(f"{f}: TOML syntax: {e}") from None
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise LaunchError(
            f"{f}: unknown top-level key(s) {sorted(unknown)} (known: {sorted(_TOP_KEYS)})"
        )
    includes = data.pop("include", [])
    if not includes:
        return data
    if not (isinstance(includes, list) and all(isinstance(i, dict) for i in includes)):
        raise LaunchError(f"{f}: include must be [[include]] tables {{file, nodes}}")
    for k in ("args", "topics"):
        if not isinstance(data.get(k, {}), dict):
            raise LaunchError(f"{f}: [{k}] must be a table")
    if not isinstance(data.get("node", []), list):
        raise LaunchError(f"{f}: node must be [[node]] tables")
    args, topics, nodes = (
        dict(data.get("args", {})),
        dict(data.get("topics", {})),
        list(data.get("node", [])),
    )
    here = path.resolve()
    for i, inc in enumerate(includes):
        key = f"include[{i}]"
        bad = set(inc) - {"file", "nodes"}
        if bad:
            raise LaunchError(
                f"{f}: {key}: unknown key(s) {sorted(bad)} (known: ['file', 'nodes'])"
            )
        if not isinstance(inc.get("file"), str) or not inc["file"]:
            raise LaunchError(
                f"{f}: {key}.file must be the path of a launch file (relative to this one)"
            )
        sub_path = path.parent / inc["file"]
        if sub_path.resolve() in stack + (here,):
            chain = " -> ".join(str(p) for p in stack + (here, sub_path.resolve()))
            raise LaunchError(f"{f}: {key}.file: include cycle: {chain}")
        try:
            sub = _read(sub_path, stack + (here,))
        except LaunchError as e:
            raise LaunchError(f"{f}: {key}.file: {e}") from None
        for k, v in sub.get("args", {}).items():
            args.setdefault(k, v)
        for t, c in sub.get("topics", {}).items():
            topics.setdefault(t, c)
        sub_nodes = [n for n in sub.get("node", []) if isinstance(n, dict)]
        wanted = inc.get("nodes")
        if wanted is not None:
            if not (isinstance(wanted, list) and all(isinstance(n, str) for n in wanted)):
                raise LaunchError(f"{f}: {key}.nodes must be a list of node names of {inc['file']}")
            have = [n.get("name") for n in sub_nodes]
            missing = [n for n in wanted if n not in have]
            if missing:
                raise LaunchError(
                    f"{f}: {key}.nodes: {inc['file']} has no node(s) {missing} "
                    f"(it has: {', '.join(str(n) for n in have)})"
                )
            sub_nodes = [n for n in sub_nodes if n.get("name") in wanted]
        for n in sub_nodes:
            n = dict(n)
            if "ready_timeout" not in n and "ready_timeout" in sub:
                n["ready_timeout"] = sub["ready_timeout"]
            n.setdefault(_ORIGIN, str(sub_path))
            nodes.append(n)
    data.update(args=args, topics=topics, node=nodes)
    return data


def load(
    path: str | os.PathLike, overrides: list[str] | None = None, sets: list[str] | None = None
) -> LaunchSpec:
    """Read and check a launch file with ``name=value`` argument overrides and
    ``node.param=value`` parameter overrides; raises ``LaunchError``."""
    path = Path(path)
    f = str(path)
    data = _read(path)
    # args
    args = dict(data.get("args", {}))
    if not isinstance(data.get("args", {}), dict):
        raise LaunchError(f"{f}: [args] must be a table")
    for item in overrides or []:
        name, sep, text = item.partition("=")
        if not sep:
            raise LaunchError(f"{f}: argument override {item!r} must be name=value")
        if name not in args:
            raise LaunchError(
                f"{f}: args.{name}: no such argument (declared: {', '.join(sorted(args)) or 'none'})"
            )
        default = args[name]
        kind = type(default) if type(default) in (str, int, float, bool, list, dict) else str
        try:
            args[name] = parse_text(name, kind, text)
        except ParamError as e:
            raise LaunchError(f"{f}: args.{name}: {e}") from None
    # topics
    topics = {}
    raw_topics = data.get("topics", {})
    if not isinstance(raw_topics, dict):
        raise LaunchError(f"{f}: [topics] must be a table")
    for t, conf in raw_topics.items():
        conf = _substitute(conf, args, f"{f}: topics.{t}")
        if isinstance(conf, str):
            conf = {"policy": conf}
        if not isinstance(conf, dict) or set(conf) - {"policy", "bind", "hwm"}:
            raise LaunchError(
                f"{f}: topics.{t!r} must be a policy or a table {{policy, bind, hwm}}"
            )
        if conf.get("policy") not in registry.POLICIES:
            raise LaunchError(
                f"{f}: topics.{t!r}: policy {conf.get('policy')!r} is not one of "
                f"{', '.join(registry.POLICIES)}"
            )
        if "hwm" in conf and not (isinstance(conf["hwm"], int) and conf["hwm"] > 0):
            raise LaunchError(f"{f}: topics.{t!r}.hwm must be a positive integer")
        topics[t] = conf
    keys = _substitute(data.get("keys"), args, f"{f}: keys")
    insecure = data.get("insecure", False)
    if not isinstance(insecure, bool):
        raise LaunchError(f"{f}: insecure must be true or false")
    from .transport import is_loopback

    for t, conf in topics.items():
        bind = conf.get("bind")
        if bind is not None and not (
            isinstance(bind, str) and bind.startswith(("tcp://", "ipc://"))
        ):
            raise LaunchError(
                f"{f}: topics.{t!r}.bind must be tcp://HOST:PORT or ipc://PATH, got {bind!r}"
            )
        if bind and not is_loopback(bind) and not keys and not insecure:
            raise LaunchError(
                f"{f}: topics.{t!r}.bind = {bind!r} is reachable from other hosts: set "
                f"keys = DIR (made by `regolab keys DIR`) or insecure = true"
            )
    default_ready = data.get("ready_timeout", 60.0)
    stop_timeout = data.get("stop_timeout", [5.0, 3.0])
    if not (isinstance(stop_timeout, list) and len(stop_timeout) == 2):
        raise LaunchError(f"{f}: stop_timeout must be [after SIGINT, after SIGTERM] in s")
    stall_timeout = _substitute(data.get("stall_timeout", 0), args, f"{f}: stall_timeout")
    if (
        isinstance(stall_timeout, bool)
        or not isinstance(stall_timeout, (int, float))
        or stall_timeout < 0
    ):
        raise LaunchError(
            f"{f}: stall_timeout must be a number of seconds >= 0 (0: no watchdog), "
            f"got {stall_timeout!r}"
        )
    # nodes
    raw_nodes = data.get("node", [])
    if not isinstance(raw_nodes, list) or not raw_nodes:
        raise LaunchError(f"{f}: no [[node]] entries")
    _ensure_import_path()
    groups = []
    seen: dict[str, str] = {}
    for i, raw in enumerate(raw_nodes):
        if not isinstance(raw, dict):
            raise LaunchError(f"{f}: node[{i}] must be a table")
        raw = dict(raw)
        origin = raw.pop(_ORIGIN, None)
        name = raw.get("name")
        key = f"node[{i}]" + (
            f" ({name}" + (f", included from {origin}" if origin else "") + ")" if name else ""
        )
        if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.\-]*", name):
            raise LaunchError(f"{f}: {key}.name must be a name of letters, digits, '_', '-', '.'")
        bad = set(raw) - _NODE_KEYS
        if bad:
            raise LaunchError(
                f"{f}: {key}: unknown key(s) {sorted(bad)} (known: {sorted(_NODE_KEYS)})"
            )
        node = _substitute(raw, args, f"{f}: {key}")
        if not isinstance(node.get("enabled", True), bool):
            raise LaunchError(f"{f}: {key}.enabled must be true or false, got {node['enabled']!r}")
        if not node.get("enabled", True):
            continue
        if ("module" in node) == ("command" in node):
            raise LaunchError(f"{f}: {key}: give exactly one of 'module' or 'command'")
        replicas = node.get("replicas", 1)
        if not isinstance(replicas, int) or isinstance(replicas, bool) or replicas < 1:
            raise LaunchError(f"{f}: {key}.replicas must be an integer >= 1")
        names = [name] if replicas == 1 else [f"{name}.{r}" for r in range(replicas)]
        for n in names:
            if n in seen:
                raise LaunchError(f"{f}: {key}: duplicate node name {n!r} (also {seen[n]})")
            seen[n] = key
        for k in ("required", "respawn"):
            if not isinstance(node.get(k, False), bool):
                raise LaunchError(f"{f}: {key}.{k} must be true or false")
        nice = node.get("nice", 0)
        if not isinstance(nice, int) or isinstance(nice, bool) or not -20 <= nice <= 19:
            raise LaunchError(f"{f}: {key}.nice must be an integer from -20 to 19")
        for k in ("provides", "requires"):
            v = node.get(k, [])
            if not (isinstance(v, list) and all(isinstance(s, str) for s in v)):
                raise LaunchError(f"{f}: {key}.{k} must be a list of service names")
        for k in ("inputs", "outputs"):
            v = node.get(k, {})
            if not isinstance(v, dict):
                raise LaunchError(f"{f}: {key}.{k} must be a table port -> topic")
            for port, topic in v.items():
                ok = isinstance(topic, str) or (
                    k == "inputs"
                    and isinstance(topic, list)
                    and all(isinstance(t, str) for t in topic)
                )
                if not ok:
                    raise LaunchError(
                        f"{f}: {key}.{k}.{port} must be a topic name"
                        + (" or a list of them" if k == "inputs" else "")
                    )
        host = node.get("host", "localhost")
        if host not in ("localhost", "127.0.0.1", socket.gethostname()):
            raise LaunchError(
                f"{f}: {key}.host = {host!r}: this launcher starts processes on this host "
                f"only; there, start it by hand: python -m MODULE -i PORT=TOPIC@tcp://THIS_HOST:PORT "
                f"--server-key TOPIC=KEY --keys DIR (bind the topic to tcp here; "
                f"`regolab topics --endpoints` lists endpoints and keys)"
            )
        ready_tcp = node.get("ready_tcp")
        if ready_tcp is not None:
            host, _, port = str(ready_tcp).rpartition(":")
            if not host or not port.isdigit():
                raise LaunchError(f"{f}: {key}.ready_tcp must be 'host:port', got {ready_tcp!r}")
            ready_tcp = (host, int(port))
        params = node.get("params", {})
        if not isinstance(params, dict):
            raise LaunchError(f"{f}: {key}.params must be a table")
        if "module" in node:
            module = node["module"]
            try:
                found = importlib.util.find_spec(module)
            except (ImportError, ValueError) as e:
                found = None
                why = str(e)
            else:
                why = "not found"
            if found is None:
                raise LaunchError(f"{f}: {key}.module: no module {module!r} ({why})")
            try:
                spec = find_params(module)
            except Exception as e:
                raise LaunchError(
                    f"{f}: {key}.module: importing {module!r} failed: {type(e).__name__}: {e}"
                ) from None
            if node.get("command") is None and spec is None:
                raise LaunchError(
                    f"{f}: {key}.module: {module!r} has no PARAMS dict to check the parameters against"
                )
        else:
            module, spec = None, None
            cmd = node["command"]
            if not (
                isinstance(cmd, list) and cmd and all(isinstance(c, (str, int, float)) for c in cmd)
            ):
                raise LaunchError(f"{f}: {key}.command must be a non-empty list of strings")
            if params or node.get("inputs") or node.get("outputs") or replicas != 1:
                raise LaunchError(
                    f"{f}: {key}: a command takes no params, inputs, outputs or replicas"
                )
        groups.append(
            {
                "key": key,
                "name": name,
                "names": names,
                "node": node,
                "module": module,
                "spec": spec,
                "params": dict(params),
                "ready_tcp": ready_tcp,
            }
        )
    by_name = {g["name"]: g for g in groups}
    for item in sets or []:
        target, sep, text = item.partition("=")
        gname, dot, pname = target.rpartition(".")
        if not sep or not dot:
            raise LaunchError(f"{f}: --set {item!r} must be node.param=value")
        g = by_name.get(gname)
        if g is None:
            raise LaunchError(f"{f}: --set {item!r}: no node {gname!r}")
        if g["module"] is None:
            raise LaunchError(f"{f}: --set {item!r}: {gname!r} is a command, it has no parameters")
        spec = g["spec"]
        if pname not in spec:
            raise LaunchError(
                f"{f}: --set {item!r}: node {gname!r} has no parameter {pname!r} "
                f"(known: {', '.join(sorted(spec))})"
            )
        try:
            g["params"][pname] = parse_text(pname, spec[pname][0], text)
        except ParamError as e:
            raise LaunchError(f"{f}: --set {item!r}: {e}") from None
    for g in groups:
        if g["spec"] is not None:
            try:
                g["params"] = resolve(g["spec"], g["params"])
            except ParamError as e:
                raise LaunchError(f"{f}: {g['key']}.params: {e}") from None
    groups = _order(groups, f)
    # topics the launch file wires but does not declare default to lossless
    for g in groups:
        for t in list(_as_topics(g["node"].get("inputs", {}))) + list(
            g["node"].get("outputs", {}).values()
        ):
            topics.setdefault(t, {"policy": "lossless"})
        if g["module"] == RECORDER:
            for t in g["params"].get("topics", []) or []:
                topics.setdefault(t, {"policy": "lossless"})
    expect: dict[str, int] = {}
    for g in groups:
        subs = set(_as_topics(g["node"].get("inputs", {})))
        if g["module"] == RECORDER:
            subs |= set(g["params"].get("topics", []) or [])
        for t in subs:
            if topics[t]["policy"] == "lossless":
                expect[t] = expect.get(t, 0) + len(g["names"])
    procs = []
    for g in groups:
        node = g["node"]
        for n in g["names"]:
            if g["module"] is not None:
                argv = [
                    sys.executable,
                    "-m",
                    g["module"],
                    "--name",
                    n,
                    "--params-json",
                    json.dumps(g["params"]),
                ]
                for port, t in node.get("inputs", {}).items():
                    for tt in [t] if isinstance(t, str) else t:
                        argv += ["--input", f"{port}={tt}"]
                for port, t in node.get("outputs", {}).items():
                    argv += ["--output", f"{port}={t}"]
                    if expect.get(t):
                        argv += ["--expect", f"{t}={expect[t]}"]
                for t in sorted(
                    set(_as_topics(node.get("inputs", {})))
                    | set(node.get("outputs", {}).values())
                    | set(g["params"].get("topics", []) if g["module"] == RECORDER else [])
                ):
                    argv += ["--policy", f"{t}={topics[t]['policy']}"]
                    if "bind" in topics[t] and t in node.get("outputs", {}).values():
                        argv += ["--bind", f"{t}={topics[t]['bind']}"]
                    if "hwm" in topics[t]:
                        argv += ["--hwm", f"{t}={topics[t]['hwm']}"]
                if keys:
                    argv += ["--keys", str(keys)]
                if insecure:
                    argv += ["--insecure"]
                kind = "node"
            else:
                argv = [str(c) for c in node["command"]]
                if argv[0] in ("python", "python3"):
                    argv[0] = sys.executable  # the venv's, like the nodes
                kind = "command"
            env = node.get("env", {})
            if not isinstance(env, dict):
                raise LaunchError(f"{f}: {g['key']}.env must be a table")
            procs.append(
                ProcSpec(
                    name=n,
                    group=g["name"],
                    argv=argv,
                    kind=kind,
                    required=node.get("required", False),
                    respawn=node.get("respawn", False),
                    respawn_max=int(node.get("respawn_max", 10)),
                    ready_tcp=g["ready_tcp"],
                    ready_timeout=float(node.get("ready_timeout", default_ready)),
                    env={k: str(v) for k, v in env.items()},
                    cwd=node.get("cwd"),
                    nice=node.get("nice", 0),
                )
            )
    return LaunchSpec(
        path=path,
        args=args,
        topics=topics,
        procs=procs,
        keys=keys,
        insecure=insecure,
        stop_timeout=(float(stop_timeout[0]), float(stop_timeout[1])),
        run_dir=_substitute(data.get("run_dir"), args, f"{f}: run_dir"),
        stall_timeout=float(stall_timeout),
    )


def _as_topics(inputs: dict):
    for t in inputs.values():
        yield from ([t] if isinstance(t, str) else t)


def _order(groups: list[dict], f: str) -> list[dict]:
    """File order, except that a node starts after the providers of the services it requires;
    a cycle of required services, or a service nobody provides, is an error."""
    provider = {}
    for g in groups:
        for s in g["node"].get("provides", []):
            if s in provider:
                raise LaunchError(
                    f"{f}: {g['key']}.provides: service {s!r} also provided by {provider[s]['name']}"
                )
            provider[s] = g
    for g in groups:
        for s in g["node"].get("requires", []):
            if s not in provider:
                raise LaunchError(f"{f}: {g['key']}.requires: no node provides service {s!r}")
    done, out, visiting = set(), [], []

    def visit(g):
        if g["name"] in done:
            return
        if g["name"] in visiting:
            cycle = visiting[visiting.index(g["name"]) :] + [g["name"]]
            raise LaunchError(
                f"{f}: {g['key']}.requires: cycle of required services: {' -> '.join(cycle)}"
            )
        visiting.append(g["name"])
        for s in g["node"].get("requires", []):
            visit(provider[s])
        visiting.pop()
        done.add(g["name"])
        out.append(g)

    for g in groups:
        visit(g)
    return out


# --- running ----------------------------------------------------------------------------------

from .node import set_parent_death_signal  # noqa: E402  (imported before any fork)


def _child_setup(sig: int, nice: int = 0) -> None:
    # runs in the child between fork and exec: die with the launcher, even by SIGKILL
    set_parent_death_signal(sig)
    if nice:
        try:
            # simulated hardware (drives, the CAN hub) keeps its timing on a loaded machine
            os.setpriority(os.PRIO_PROCESS, 0, nice)
        except OSError:
            pass  # raising priority needs root (CAP_SYS_NICE); run at the default then


class _Proc:
    def __init__(self, spec: ProcSpec):
        self.spec = spec
        self.popen: subprocess.Popen | None = None
        self.started = 0.0
        self.restarts = 0
        self.next_start: float | None = None
        self.done = False
        self.rc: int | None = None
        self.reader: threading.Thread | None = None
        self.last_line = ""  # its last output line: the reason of a failed start


class Launcher:
    """Runs a ``LaunchSpec``; ``run()`` returns the exit status (see module docstring)."""

    def __init__(self, spec: LaunchSpec, run_dir: str | None = None, out=sys.stdout):
        self.spec = spec
        self.out = out
        self._lock = threading.Lock()
        self._stop_reason: str | None = None
        self._status = 0
        self._pgid: int | None = None
        self._pgids: set[int] = set()
        explicit = run_dir or spec.run_dir
        self.keep_run_dir = bool(explicit)
        self.run_dir = Path(explicit) if explicit else registry.root_dir() / str(os.getpid())
        self.procs = [_Proc(p) for p in spec.procs]
        self._stopping = False

    def say(self, name: str, line: str) -> None:
        with self._lock:
            try:
                self.out.write(f"{name:>14} | {line.rstrip()}\n")
                self.out.flush()
            except (OSError, ValueError):
                pass  # our stdout went away (a closed pipe): the run goes on

    def _reader(self, proc: _Proc, stream) -> None:
        for raw in iter(stream.readline, b""):
            line = raw.decode(errors="replace")
            if line.strip():
                proc.last_line = line.strip()
            self.say(proc.spec.name, line)
        stream.close()

    def _env(self, spec: ProcSpec) -> dict:
        env = dict(os.environ)
        env.update(spec.env)
        py = [str(PROJECT_ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
        env.update(
            {
                "PYTHONPATH": os.pathsep.join(dict.fromkeys(py)),
                "PYTHONUNBUFFERED": "1",
                "REGOLAB_RUN_DIR": str(self.run_dir),
                "REGOLAB_PARENT_PID": str(os.getpid()),
                "REGOLAB_LAUNCHED": "1",
                "REGOLAB_LAUNCH_FILE": str(self.spec.path.absolute()),
            }
        )
        if "out" in self.spec.args:
            env["REGOLAB_OUT"] = str(self.spec.args["out"])
        return env

    def _start(self, proc: _Proc) -> None:
        spec = proc.spec
        sig = signal.SIGTERM if spec.kind == "node" else signal.SIGKILL
        kw = dict(
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            env=self._env(spec),
            cwd=spec.cwd,
            preexec_fn=lambda: _child_setup(sig, spec.nice),
        )
        try:
            # all children in one process group of their own: Ctrl-C reaches only the launcher,
            # which then stops them in order
            proc.popen = subprocess.Popen(spec.argv, process_group=self._pgid or 0, **kw)
            pgid = self._pgid or proc.popen.pid
        except (PermissionError, subprocess.SubprocessError):
            # the group is gone (all its members exited): this child starts a new one
            proc.popen = subprocess.Popen(spec.argv, process_group=0, **kw)
            pgid = self._pgid = proc.popen.pid
        except FileNotFoundError as e:
            raise LaunchError(
                f"{self.spec.path}: {spec.name}: cannot start {spec.argv[0]!r}: {e.strerror}"
            ) from None
        if self._pgid is None:
            self._pgid = pgid
        self._pgids.add(pgid)
        proc.started = time.monotonic()
        proc.next_start = None
        proc.reader = threading.Thread(
            target=self._reader, args=(proc, proc.popen.stdout), daemon=True
        )
        proc.reader.start()
        if spec.kind == "command":
            registry.write_json(
                self.run_dir / "nodes" / f"{registry.escape(spec.name)}.json",
                {
                    "node": spec.name,
                    "pid": proc.popen.pid,
                    "state": "running",
                    "kind": "command",
                    "time": time.time(),
                    "uptime_s": 0.0,
                    "topics": [],
                },
            )

    def _is_ready(self, proc: _Proc) -> bool:
        spec = proc.spec
        if spec.ready_tcp is not None:
            try:
                with socket.create_connection(spec.ready_tcp, timeout=0.2):
                    return True
            except OSError:
                return False
        if spec.kind == "command":
            return True
        hb = registry.read_json(self.run_dir / "nodes" / f"{registry.escape(spec.name)}.json")
        if not hb or hb.get("pid") != proc.popen.pid:
            return False
        # "stopped" without ever "ready" is a node that failed at start (its Node closed on
        # the way out): _wait_ready reports the failure
        return hb.get("state") in ("ready", "stopping") or (
            hb.get("state") == "stopped" and (hb.get("was_ready", True) or proc.popen.poll() == 0)
        )

    def _wait_ready(self, proc: _Proc) -> None:
        spec = proc.spec
        deadline = time.monotonic() + spec.ready_timeout
        while not self._stopping:
            if self._is_ready(proc):
                self.say(
                    "launch",
                    f"{spec.name} ready (pid {proc.popen.pid}, "
                    f"{time.monotonic() - proc.started:.1f} s)",
                )
                return
            rc = proc.popen.poll()
            if rc is not None:
                if rc == 0 and spec.ready_tcp is None:
                    return  # finished its work before we looked: that is ready enough
                if proc.reader is not None:
                    proc.reader.join(1.0)
                why = f": {proc.last_line}" if proc.last_line else ""
                raise LaunchError(
                    f"{self.spec.path}: node {spec.name!r} exited with status {rc} "
                    f"before it was ready{why}"
                )
            if time.monotonic() > deadline:
                raise LaunchError(
                    f"{self.spec.path}: node {spec.name!r} did not report ready within "
                    f"{spec.ready_timeout:.0f} s"
                )
            time.sleep(0.05)

    def _on_signal(self, signum, frame) -> None:
        if self._stop_reason is None:
            self._stop_reason = f"signal {signal.Signals(signum).name}"
            self._status = 128 + signum if signum != signal.SIGINT else 130
        self._stopping = True

    def _setup_run_dir(self) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        for sub in ("nodes", "topics", "subs", "services"):
            d = self.run_dir / sub
            if d.is_dir():  # leftovers of an earlier run in the same folder
                for p in d.rglob("*.json"):
                    data = registry.read_json(p)
                    if not data or not registry.pid_alive(data.get("pid", -1)):
                        registry.remove(p)
        registry.remove(self.run_dir / watchdog.STOP_FILE)
        registry.write_json(
            self.run_dir / "launch.json",
            {
                "pid": os.getpid(),
                "file": str(self.spec.path.absolute()),
                "args": self.spec.args,
                "topics": self.spec.topics,
                "time": time.time(),
                "nodes": [p.name for p in self.spec.procs],
            },
        )
        runs = registry.root_dir() / "runs"
        runs.mkdir(parents=True, exist_ok=True)
        (runs / str(os.getpid())).write_text(str(self.run_dir.absolute()))

    def run(self) -> int:
        old = {
            s: signal.signal(s, self._on_signal)
            for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
        }
        self._setup_run_dir()
        self.say("launch", f"{self.spec.path} run dir {self.run_dir}")
        try:
            for proc in self.procs:
                if self._stopping:
                    break
                self._start(proc)
                self._wait_ready(proc)
            if not self._stopping:
                self.say("launch", f"all {len(self.procs)} process(es) up")
            self._supervise()
        except LaunchError as e:
            self.say("launch", f"ERROR {e}")
            self._status = self._status or 1
        finally:
            self._stop_all()
            for s, h in old.items():
                signal.signal(s, h)
            registry.remove(registry.root_dir() / "runs" / str(os.getpid()))
            registry.remove(self.run_dir / "launch.json")
            if not self.keep_run_dir:
                shutil.rmtree(self.run_dir, ignore_errors=True)
            shm.remove_segments(self.run_dir)  # what killed publishers left in /dev/shm
        self.say("launch", f"exit status {self._status}")
        return self._status

    def _supervise(self) -> None:
        next_watch = time.monotonic() + 1.0
        self._watch_from = time.time()
        while not self._stopping:
            now = time.monotonic()
            if self.spec.stall_timeout > 0 and now >= next_watch:
                next_watch = now + 1.0
                self._watch()
                if self._stopping:
                    return
            alive = 0
            for proc in self.procs:
                if proc.next_start is not None:
                    alive += 1
                    if now >= proc.next_start:
                        proc.restarts += 1
                        self.say("launch", f"respawning {proc.spec.name} (restart {proc.restarts})")
                        self._start(proc)
                    continue
                if proc.done or proc.popen is None:
                    continue
                rc = proc.popen.poll()
                if rc is None:
                    alive += 1
                    continue
                self._exited(proc, rc, now)
                if self._stopping:
                    return
                if proc.next_start is not None:
                    alive += 1
            if alive == 0:
                self._stop_reason = self._stop_reason or "every process has exited"
                return
            time.sleep(0.05)

    def _watch(self) -> None:
        """End the run when a node has waited ``stall_timeout`` s without progress."""
        pids = {
            p.spec.name: p.popen.pid
            for p in self.procs
            if p.spec.kind == "node" and p.popen is not None and p.popen.poll() is None
        }
        # the clock starts when every process is up: starting them is not a stage's work
        hits = watchdog.stalled(self.run_dir, self.spec.stall_timeout, pids, since=self._watch_from)
        if hits:
            self._stop_reason = "stalled: " + "; ".join(
                f"{name} has made no progress for {idle:.0f} s (stall_timeout "
                f"{self.spec.stall_timeout:g} s), waiting for {what}"
                for name, idle, what in hits
            )
            self.say("launch", f"ERROR {self._stop_reason}")
            self._status = self._status or 1
            self._stopping = True

    def _exited(self, proc: _Proc, rc: int, now: float) -> None:
        spec = proc.spec
        if proc.reader is not None:
            proc.reader.join(1.0)
        self.say("launch", f"{spec.name} exited with status {rc}")
        why = watchdog.ended(self.run_dir, spec.name, proc.popen.pid) if rc != 0 else None
        if why is not None:
            proc.done, proc.rc = True, rc
            self._stop_reason = f"{spec.name} ended the run: {why}"
            self.say("launch", f"ERROR {self._stop_reason}")
            self._status = self._status or 1
            self._stopping = True
            return
        if spec.required:
            proc.done, proc.rc = True, rc
            self._stop_reason = f"required node {spec.name} exited with status {rc}"
            if rc != 0:
                self._status = self._status or (rc if 0 < rc < 256 else 1)
            self._stopping = True
            return
        if rc != 0 and spec.respawn and proc.restarts < spec.respawn_max:
            ran = now - proc.started
            if ran > 30:
                proc.restarts = 0
            delay = min(0.5 * 2**proc.restarts, 30.0)
            proc.next_start = now + delay
            self.say("launch", f"{spec.name} will respawn in {delay:.1f} s")
            return
        proc.done, proc.rc = True, rc
        if rc != 0:
            self._status = self._status or 1

    def _alive(self) -> list[_Proc]:
        return [p for p in self.procs if p.popen is not None and p.popen.poll() is None]

    def _signal_all(self, sig: int) -> None:
        # once per process (a node takes a second SIGINT as "exit now"), grandchildren included
        for pgid in self._pgids:
            try:
                os.killpg(pgid, sig)
            except (ProcessLookupError, PermissionError):
                pass

    def _stop_all(self) -> None:
        self._stopping = True
        if self._stop_reason:
            self.say("launch", f"stopping: {self._stop_reason}")
            try:  # the report node says in report.json why the run ended
                watchdog.write_stop(self.run_dir, self._stop_reason, self._status)
            except OSError:
                pass
        # nodes first, external commands (a CAN hub, say) after them: the nodes' last words
        # (a drive's quick stop, a lossless flush) still have their bus while they stop
        nodes = [p for p in self._alive() if p.spec.kind == "node"]
        if nodes and any(p.spec.kind == "command" for p in self._alive()):
            for p in nodes:
                try:
                    os.kill(p.popen.pid, signal.SIGINT)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + self.spec.stop_timeout[0]
            while any(p.popen.poll() is None for p in nodes) and time.monotonic() < deadline:
                time.sleep(0.05)
        for sig, wait in (
            (signal.SIGINT, self.spec.stop_timeout[0]),
            (signal.SIGTERM, self.spec.stop_timeout[1]),
            (signal.SIGKILL, 5.0),
        ):
            if not self._alive() and sig != signal.SIGKILL:
                continue
            if self._alive():
                if sig != signal.SIGINT:
                    self.say(
                        "launch",
                        f"sending {signal.Signals(sig).name} to "
                        f"{', '.join(p.spec.name for p in self._alive())}",
                    )
                self._signal_all(sig)
            elif sig == signal.SIGKILL:
                self._signal_all(sig)  # grandchildren left in the group
                break
            deadline = time.monotonic() + wait
            while self._alive() and time.monotonic() < deadline:
                time.sleep(0.05)
        for p in self.procs:
            if p.popen is not None:
                try:
                    p.popen.wait(1.0)
                except subprocess.TimeoutExpired:
                    pass
                if p.reader is not None:
                    p.reader.join(1.0)
                if p.spec.kind == "command":
                    registry.remove(self.run_dir / "nodes" / f"{registry.escape(p.spec.name)}.json")


def main(argv: list[str]) -> int:
    import argparse

    ap = argparse.ArgumentParser(
        prog="regolab launch", description="start the nodes of a launch file"
    )
    ap.add_argument("file")
    ap.add_argument("overrides", nargs="*", metavar="name=value", help="launch argument overrides")
    ap.add_argument("--set", action="append", default=[], metavar="node.param=value")
    ap.add_argument("--run-dir", default=None)
    ap.add_argument("--check", action="store_true", help="only validate the launch file")
    a = ap.parse_intermixed_args(argv)
    try:
        spec = load(a.file, a.overrides, a.set)
    except LaunchError as e:
        print(f"regolab launch: {e}", file=sys.stderr)
        return 2
    if a.check:
        for p in spec.procs:
            print(f"{p.name}: {' '.join(p.argv)}")
        return 0
    return Launcher(spec, a.run_dir).run()
