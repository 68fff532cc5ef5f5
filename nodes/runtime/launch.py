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
    stop_last = false           # true: stopped after the other nodes, with the commands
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

    host_timeout = 15           # s of silence after which another host is taken as gone
    [hosts.lab2]                # another host, reached over OpenSSH (nodes/runtime/hosts.py)
    address = "192.0.2.7"
    checkout = "/home/op/regolab"
    # and in a [[node]] block: host = "lab2" (default: this host)

An included file adds its ``[args]``, ``[topics]`` and ``[hosts]`` that this file does not
declare (this file's values win, and command-line overrides reach the included nodes too).
A topic wired between nodes of different hosts is bound on tcp at each publisher's host,
CURVE with ``keys`` or, without, keys the launcher makes for the run.

``${arg}`` alone in a string is replaced by the typed value, inside a longer string by its
text. Everything is checked before any process starts (``LaunchError`` names file, node and
key): ``load`` parses the file (``parse``: includes expanded), validates it (``validate``: every
key, and each node's ``params`` against its module's ``PARAMS``: types, choices, required ones)
and builds the processes (``build``: each node's command line from ``node_argv``).
``regolab launch FILE --check`` does just that and starts nothing.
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
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from . import hosts, registry, shm, watchdog
from .params import Param, ParamError, as_spec, check_choice, parse_text, resolve

PROJECT_ROOT = Path(__file__).resolve().parents[2]
_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)\}")
_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.\-]*")
_TOP_KEYS = {
    "hosts",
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
    "host_timeout",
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
    "stop_last",
    "enabled",
}
RECORDER = "nodes.runtime.record"
HOST_TIMEOUT_S = hosts.LOST_AFTER_S  # default host_timeout
# what a launcher sets in its children's environment: not inherited from an outer run
LAUNCHER_VARS = (
    "REGOLAB_RUN_DIR",
    "REGOLAB_PARENT_PID",
    "REGOLAB_LAUNCHED",
    "REGOLAB_LAUNCH_FILE",
    "REGOLAB_OUT",
)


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
    host: str | None = None  # a name of [hosts]; None: the launcher's host
    # stopped after the other nodes (a simulated drive: its master's last words reach it)
    stop_last: bool = False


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
    hosts: dict[str, hosts.HostSpec] = field(default_factory=dict)  # those its nodes run on
    host_timeout: float = HOST_TIMEOUT_S  # s of silence after which a host is lost


# --- a node's command line ----------------------------------------------------------------------


def node_argv(
    module: str,
    name: str | None = None,
    params: Mapping[str, Any] | None = None,
    *,
    inputs: Mapping[str, str | Sequence[str]] | None = None,
    outputs: Mapping[str, str] | None = None,
    policies: Mapping[str, str] | None = None,
    expect: Mapping[str, int] | None = None,
    bind: Mapping[str, str] | None = None,
    hwm: Mapping[str, int] | None = None,
    server_keys: Mapping[str, str] | None = None,
    keys: str | os.PathLike | None = None,
    insecure: bool = False,
    run_dir: str | os.PathLike | None = None,
    extra: Sequence[str] = (),
    python: str = sys.executable,
) -> list[str]:
    """The command line of a regolab node process (``Node``'s options, nodes/runtime/node.py).

    module: the node's module (``python -m``); name: its node name (replicas: NAME.i);
    params: typed parameter values (``--params-json``); inputs: port -> topic or topics
    (``TOPIC@ENDPOINT``: the publisher at that endpoint, e.g. on another host); outputs: port
    -> topic; policies: topic -> delivery policy; expect: topic -> subscribers to wait for
    before the first message (of an output); bind / hwm: topic -> endpoint / high-water mark;
    server_keys: topic -> CURVE public key of its publisher at an endpoint; keys: CURVE key
    folder; run_dir: the run directory (else the node's ``$REGOLAB_RUN_DIR``); extra: further
    options as given (``-p K=V``, ``--log-level``).
    """
    argv = [python, "-m", module]
    if name is not None:
        argv += ["--name", name]
    if params is not None:
        argv += ["--params-json", json.dumps(dict(params))]
    for port, topics in (inputs or {}).items():
        for t in [topics] if isinstance(topics, str) else topics:
            argv += ["--input", f"{port}={t}"]
    expect = dict(expect or {})
    for port, t in (outputs or {}).items():
        argv += ["--output", f"{port}={t}"]
        if expect.get(t):
            argv += ["--expect", f"{t}={expect.pop(t)}"]
    bind, hwm = dict(bind or {}), dict(hwm or {})
    for t, policy in (policies or {}).items():
        argv += ["--policy", f"{t}={policy}"]
        if t in bind:
            argv += ["--bind", f"{t}={bind.pop(t)}"]
        if t in hwm:
            argv += ["--hwm", f"{t}={hwm.pop(t)}"]
    for flag, rest in (
        ("--expect", expect),
        ("--bind", bind),
        ("--hwm", hwm),
        ("--server-key", server_keys or {}),
    ):
        for t, v in rest.items():
            argv += [flag, f"{t}={v}"]
    if keys:
        argv += ["--keys", str(keys)]
    if insecure:
        argv += ["--insecure"]
    if run_dir is not None:
        argv += ["--run-dir", str(run_dir)]
    return argv + list(extra)


def node_env(
    env: Mapping[str, str] | None = None,
    pythonpath: Sequence[str | os.PathLike] = (),
    base: Mapping[str, str] | None = None,
) -> dict[str, str]:
    """The environment of a node process: ``base`` (default ``os.environ``) without an outer
    launcher's ``LAUNCHER_VARS``, then ``env`` over it; the project first on ``PYTHONPATH``,
    then ``pythonpath``, then what was there; output unbuffered (its lines reach the
    launcher as they are written)."""
    out = {k: v for k, v in (os.environ if base is None else base).items()}
    for k in LAUNCHER_VARS:
        out.pop(k, None)
    out.update({k: str(v) for k, v in (env or {}).items()})
    py = [str(PROJECT_ROOT), *map(str, pythonpath)]
    py += [p for p in out.get("PYTHONPATH", "").split(os.pathsep) if p]
    out["PYTHONPATH"] = os.pathsep.join(dict.fromkeys(py))
    out["PYTHONUNBUFFERED"] = "1"
    return out


# --- step 1, parse: the file as written, its includes expanded ----------------------------------


@dataclass
class NodeBlock:
    """A ``[[node]]`` table as written (not yet checked) and the included file it comes from."""

    table: Any
    origin: str | None = None


@dataclass
class LaunchFile:
    """A launch file as written, its ``[[include]]`` entries expanded; nothing substituted."""

    path: Path
    settings: dict  # the top-level keys other than args, topics, node, include
    args: dict = field(default_factory=dict)
    topics: dict = field(default_factory=dict)
    nodes: list[NodeBlock] = field(default_factory=list)


def read_toml(path: Path, error: type[Exception]) -> dict:
    """The TOML file at ``path``; ``error`` naming the file when it cannot be read or parsed."""
    try:
        return tomllib.loads(path.read_text())
    except OSError as e:
        raise error(f"{path}: cannot read: {e.strerror}") from None
    except tomllib.TOMLDecodeError as e:
        raise error(f"{path}: TOML syntax: {e}") from None


def parse(path: str | os.PathLike, stack: tuple = ()) -> LaunchFile:
    """The TOML of a launch file with its ``[[include]]`` entries expanded (recursively):
    each one adds the included file's ``[args]`` defaults and ``[topics]`` that this file
    does not declare itself (this file's win), and its ``[[node]]`` blocks (all, or those
    named in ``nodes``, in the included file's order) after this file's own nodes; an
    included node without ``ready_timeout`` keeps its file's top-level one. Substitution
    happens in ``validate``, with the arguments of the file given to ``load``."""
    path = Path(path)
    f = str(path)
    data = read_toml(path, LaunchError)
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise LaunchError(
            f"{f}: unknown top-level key(s) {sorted(unknown)} (known: {sorted(_TOP_KEYS)})"
        )
    for k in ("args", "topics"):
        if not isinstance(data.get(k, {}), dict):
            raise LaunchError(f"{f}: [{k}] must be a table")
    if not isinstance(data.get("node", []), list):
        raise LaunchError(f"{f}: node must be [[node]] tables")
    includes = data.pop("include", [])
    if not (isinstance(includes, list) and all(isinstance(i, dict) for i in includes)):
        raise LaunchError(f"{f}: include must be [[include]] tables {{file, nodes}}")
    lf = LaunchFile(
        path=path,
        settings={k: v for k, v in data.items() if k not in ("args", "topics", "node")},
        args=dict(data.get("args", {})),
        topics=dict(data.get("topics", {})),
        nodes=[NodeBlock(t) for t in data.get("node", [])],
    )
    here = path.resolve()
    for i, inc in enumerate(includes):
        _include(lf, f"include[{i}]", inc, stack + (here,))
    return lf


def _include(lf: LaunchFile, key: str, inc: dict, stack: tuple) -> None:
    f = str(lf.path)
    bad = set(inc) - {"file", "nodes"}
    if bad:
        raise LaunchError(f"{f}: {key}: unknown key(s) {sorted(bad)} (known: ['file', 'nodes'])")
    if not isinstance(inc.get("file"), str) or not inc["file"]:
        raise LaunchError(
            f"{f}: {key}.file must be the path of a launch file (relative to this one)"
        )
    sub_path = lf.path.parent / inc["file"]
    if sub_path.resolve() in stack:
        chain = " -> ".join(str(p) for p in stack + (sub_path.resolve(),))
        raise LaunchError(f"{f}: {key}.file: include cycle: {chain}")
    try:
        sub = parse(sub_path, stack)
    except LaunchError as e:
        raise LaunchError(f"{f}: {key}.file: {e}") from None
    for k, v in sub.args.items():
        lf.args.setdefault(k, v)
    for t, c in sub.topics.items():
        lf.topics.setdefault(t, c)
    if isinstance(sub.settings.get("hosts"), dict):
        mine = lf.settings["hosts"] = dict(lf.settings.get("hosts") or {})
        for h, c in sub.settings["hosts"].items():
            mine.setdefault(h, c)
    sub_nodes = [b for b in sub.nodes if isinstance(b.table, dict)]
    wanted = inc.get("nodes")
    if wanted is not None:
        if not (isinstance(wanted, list) and all(isinstance(n, str) for n in wanted)):
            raise LaunchError(f"{f}: {key}.nodes must be a list of node names of {inc['file']}")
        have = [b.table.get("name") for b in sub_nodes]
        missing = [n for n in wanted if n not in have]
        if missing:
            raise LaunchError(
                f"{f}: {key}.nodes: {inc['file']} has no node(s) {missing} "
                f"(it has: {', '.join(str(n) for n in have)})"
            )
        sub_nodes = [b for b in sub_nodes if b.table.get("name") in wanted]
    for b in sub_nodes:
        table = dict(b.table)
        if "ready_timeout" not in table and "ready_timeout" in sub.settings:
            table["ready_timeout"] = sub.settings["ready_timeout"]
        lf.nodes.append(NodeBlock(table, b.origin or str(sub_path)))


# --- step 2, validate: every value checked, arguments substituted, parameters resolved ---------


@dataclass
class NodePlan:
    """One ``[[node]]`` block, checked: a regolab node (``module``) or any other program
    (``command``), its replicas' names and its resolved parameters."""

    key: str  # where it is written, for errors: "node[3] (stereo, included from ...)"
    name: str
    names: list[str]  # its processes: [name], or name.0, name.1 ... for replicas
    module: str | None = None
    command: list[str] | None = None
    param_spec: dict[str, Param] | None = None
    params: dict = field(default_factory=dict)
    inputs: dict[str, list[str]] = field(default_factory=dict)
    outputs: dict[str, str] = field(default_factory=dict)
    provides: list[str] = field(default_factory=list)
    requires: list[str] = field(default_factory=list)
    required: bool = False
    respawn: bool = False
    respawn_max: int = 10
    ready_tcp: tuple[str, int] | None = None
    ready_timeout: float = 60.0
    env: dict[str, str] = field(default_factory=dict)
    cwd: str | None = None
    nice: int = 0
    host: str | None = None  # a name of [hosts]; None: the launcher's host
    stop_last: bool = False
    from_args: dict[str, str] = field(default_factory=dict)  # param -> the ${arg} it is

    def subscribed(self) -> list[str]:
        """The topics it subscribes to, in the order they are wired (a recorder: the ones
        it records too)."""
        subs = [t for ts in self.inputs.values() for t in ts]
        if self.module == RECORDER:
            subs += list(self.params.get("topics", []) or [])
        return list(dict.fromkeys(subs))

    def wired(self) -> list[str]:
        """Every topic it subscribes to or publishes, inputs and outputs first."""
        ins = [t for ts in self.inputs.values() for t in ts]
        return list(dict.fromkeys(ins + list(self.outputs.values()) + self.subscribed()))


@dataclass
class LaunchPlan:
    """A launch file checked: its arguments, topics, settings and nodes in start order."""

    path: Path
    args: dict
    topics: dict  # topic -> {"policy", "bind"?, "hwm"?}
    nodes: list[NodePlan]
    keys: str | None = None
    insecure: bool = False
    ready_timeout: float = 60.0
    stop_timeout: tuple[float, float] = (5.0, 3.0)
    stall_timeout: float = 0.0
    run_dir: str | None = None
    hosts: dict[str, hosts.HostSpec] = field(default_factory=dict)
    host_timeout: float = HOST_TIMEOUT_S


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


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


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


def _override_args(lf: LaunchFile, overrides: Sequence[str]) -> dict:
    """The file's ``[args]`` with ``name=value`` overrides, each typed as its default."""
    f = str(lf.path)
    args = dict(lf.args)
    for item in overrides:
        name, sep, text = item.partition("=")
        if not sep:
            raise LaunchError(f"{f}: argument override {item!r} must be name=value")
        if name not in args:
            declared = ", ".join(sorted(args)) or "none"
            raise LaunchError(f"{f}: args.{name}: no such argument (declared: {declared})")
        default = args[name]
        kind = type(default) if type(default) in (str, int, float, bool, list, dict) else str
        try:
            args[name] = parse_text(name, kind, text)
        except ParamError as e:
            raise LaunchError(f"{f}: args.{name}: {e}") from None
    return args


def _validate_settings(lf: LaunchFile, args: dict, plan: LaunchPlan) -> None:
    """The top-level keys (keys, insecure, ready_timeout, stop_timeout, stall_timeout,
    run_dir) into ``plan``."""
    f = str(lf.path)
    s = {k: _substitute(v, args, f"{f}: {k}") for k, v in lf.settings.items()}
    keys = s.get("keys")
    if keys is not None and not isinstance(keys, str):
        raise LaunchError(f"{f}: keys must be the path of a key folder, got {keys!r}")
    insecure = s.get("insecure", False)
    if not isinstance(insecure, bool):
        raise LaunchError(f"{f}: insecure must be true or false")
    ready = s.get("ready_timeout", 60.0)
    if not _is_number(ready) or ready <= 0:
        raise LaunchError(f"{f}: ready_timeout must be a number of seconds > 0, got {ready!r}")
    stop = s.get("stop_timeout", [5.0, 3.0])
    if not (isinstance(stop, list) and len(stop) == 2 and all(_is_number(v) for v in stop)):
        raise LaunchError(f"{f}: stop_timeout must be [after SIGINT, after SIGTERM] in s")
    stall = s.get("stall_timeout", 0)
    if not _is_number(stall) or stall < 0:
        raise LaunchError(
            f"{f}: stall_timeout must be a number of seconds >= 0 (0: no watchdog), got {stall!r}"
        )
    run_dir = s.get("run_dir")
    if run_dir is not None and not isinstance(run_dir, str):
        raise LaunchError(f"{f}: run_dir must be a path, got {run_dir!r}")
    try:
        plan.hosts = hosts.parse_hosts(s.get("hosts"), f)
    except ValueError as e:
        raise LaunchError(str(e)) from None
    host_timeout = s.get("host_timeout", hosts.LOST_AFTER_S)
    if not _is_number(host_timeout) or host_timeout < 2 * hosts.PING_S:
        raise LaunchError(
            f"{f}: host_timeout must be a number of seconds >= {2 * hosts.PING_S:g} (the "
            f"silence after which another host is taken as gone), got {host_timeout!r}"
        )
    plan.host_timeout = float(host_timeout)
    plan.keys, plan.insecure, plan.ready_timeout = keys, insecure, float(ready)
    plan.stop_timeout = (float(stop[0]), float(stop[1]))
    plan.stall_timeout, plan.run_dir = float(stall), run_dir


def _validate_topics(lf: LaunchFile, args: dict, plan: LaunchPlan) -> None:
    """``[topics]`` into ``plan.topics``: each a policy, a bind endpoint (reachable from other
    hosts only with CURVE keys or ``insecure``) and a high-water mark."""
    from .transport import is_loopback

    f = str(lf.path)
    for t, conf in lf.topics.items():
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
        if "hwm" in conf and not (_is_int(conf["hwm"]) and conf["hwm"] > 0):
            raise LaunchError(f"{f}: topics.{t!r}.hwm must be a positive integer")
        bind = conf.get("bind")
        if bind is not None and not (
            isinstance(bind, str) and bind.startswith(("tcp://", "ipc://"))
        ):
            raise LaunchError(
                f"{f}: topics.{t!r}.bind must be tcp://HOST:PORT or ipc://PATH, got {bind!r}"
            )
        if bind and not is_loopback(bind) and not plan.keys and not plan.insecure:
            raise LaunchError(
                f"{f}: topics.{t!r}.bind = {bind!r} is reachable from other hosts: set "
                f"keys = DIR (made by `regolab keys DIR`) or insecure = true"
            )
        plan.topics[t] = conf


def _check_host(node: dict, where: str, known: Mapping[str, hosts.HostSpec]) -> str | None:
    """The ``[hosts]`` name a node runs on, None for the launcher's own host."""
    host = node.get("host", "")
    if host in ("", "localhost", "127.0.0.1", socket.gethostname()):
        return None
    if not isinstance(host, str) or host not in known:
        raise LaunchError(
            f"{where}.host = {host!r}: not a host of [hosts] "
            f"(declared: {', '.join(sorted(known)) or 'none'}); give it a [hosts.NAME] table "
            f"{{address, checkout, user}}"
        )
    return host


def _validate_node(
    f: str,
    i: int,
    block: NodeBlock,
    args: dict,
    ready_timeout: float,
    known_hosts: Mapping[str, hosts.HostSpec] | None = None,
) -> NodePlan | None:
    """One ``[[node]]`` block checked and substituted (None: ``enabled`` false)."""
    if not isinstance(block.table, dict):
        raise LaunchError(f"{f}: node[{i}] must be a table")
    raw = block.table
    name = raw.get("name")
    key = f"node[{i}]" + (
        f" ({name}" + (f", included from {block.origin}" if block.origin else "") + ")"
        if name
        else ""
    )
    at = f"{f}: {key}"
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise LaunchError(f"{at}.name must be a name of letters, digits, '_', '-', '.'")
    bad = set(raw) - _NODE_KEYS
    if bad:
        raise LaunchError(f"{at}: unknown key(s) {sorted(bad)} (known: {sorted(_NODE_KEYS)})")
    node = _substitute(raw, args, at)
    if not isinstance(node.get("enabled", True), bool):
        raise LaunchError(f"{at}.enabled must be true or false, got {node['enabled']!r}")
    if not node.get("enabled", True):
        return None
    if ("module" in node) == ("command" in node):
        raise LaunchError(f"{at}: give exactly one of 'module' or 'command'")
    replicas = node.get("replicas", 1)
    if not _is_int(replicas) or replicas < 1:
        raise LaunchError(f"{at}.replicas must be an integer >= 1")
    for k in ("required", "respawn", "stop_last"):
        if not isinstance(node.get(k, False), bool):
            raise LaunchError(f"{at}.{k} must be true or false")
    respawn_max = node.get("respawn_max", 10)
    if not _is_int(respawn_max) or respawn_max < 0:
        raise LaunchError(f"{at}.respawn_max must be an integer >= 0, got {respawn_max!r}")
    nice = node.get("nice", 0)
    if not _is_int(nice) or not -20 <= nice <= 19:
        raise LaunchError(f"{at}.nice must be an integer from -20 to 19")
    for k in ("provides", "requires"):
        v = node.get(k, [])
        if not (isinstance(v, list) and all(isinstance(s, str) for s in v)):
            raise LaunchError(f"{at}.{k} must be a list of service names")
    for k in ("inputs", "outputs"):
        v = node.get(k, {})
        if not isinstance(v, dict):
            raise LaunchError(f"{at}.{k} must be a table port -> topic")
        for port, topic in v.items():
            ok = isinstance(topic, str) or (
                k == "inputs" and isinstance(topic, list) and all(isinstance(t, str) for t in topic)
            )
            if not ok:
                raise LaunchError(
                    f"{at}.{k}.{port} must be a topic name"
                    + (" or a list of them" if k == "inputs" else "")
                )
    on_host = _check_host(node, at, known_hosts or {})
    ready_tcp = node.get("ready_tcp")
    if ready_tcp is not None:
        host, _, port = str(ready_tcp).rpartition(":")
        if not host or not port.isdigit():
            raise LaunchError(f"{at}.ready_tcp must be 'host:port', got {ready_tcp!r}")
        ready_tcp = (host, int(port))
    ready = node.get("ready_timeout", ready_timeout)
    if not _is_number(ready) or ready <= 0:
        raise LaunchError(f"{at}.ready_timeout must be a number of seconds > 0, got {ready!r}")
    env = node.get("env", {})
    if not isinstance(env, dict):
        raise LaunchError(f"{at}.env must be a table")
    cwd = node.get("cwd")
    if cwd is not None and not isinstance(cwd, str):
        raise LaunchError(f"{at}.cwd must be a folder's path, got {cwd!r}")
    params = node.get("params", {})
    if not isinstance(params, dict):
        raise LaunchError(f"{at}.params must be a table")
    raw_params = raw.get("params", {})
    plan = NodePlan(
        key=key,
        name=name,
        names=[name] if replicas == 1 else [f"{name}.{r}" for r in range(replicas)],
        params=dict(params),
        from_args={
            k: m.group(1)
            for k, v in raw_params.items()
            if isinstance(v, str) and (m := _VAR.fullmatch(v))
        },
        inputs={
            p: [t] if isinstance(t, str) else list(t) for p, t in node.get("inputs", {}).items()
        },
        outputs=dict(node.get("outputs", {})),
        provides=list(node.get("provides", [])),
        requires=list(node.get("requires", [])),
        required=node.get("required", False),
        respawn=node.get("respawn", False),
        respawn_max=respawn_max,
        ready_tcp=ready_tcp,
        ready_timeout=float(ready),
        env={k: str(v) for k, v in env.items()},
        cwd=cwd,
        nice=nice,
        host=on_host,
        stop_last=node.get("stop_last", False),
    )
    if "module" in node:
        plan.module = node["module"]
        plan.param_spec = _module_params(plan.module, at)
    else:
        cmd = node["command"]
        if not (
            isinstance(cmd, list) and cmd and all(isinstance(c, (str, int, float)) for c in cmd)
        ):
            raise LaunchError(f"{at}.command must be a non-empty list of strings")
        if params or plan.inputs or plan.outputs or replicas != 1:
            raise LaunchError(f"{at}: a command takes no params, inputs, outputs or replicas")
        plan.command = [str(c) for c in cmd]
    return plan


def _module_params(module: Any, at: str) -> dict[str, Param]:
    """The parameter spec of node module ``module`` (LaunchError when there is none)."""
    if not isinstance(module, str):
        raise LaunchError(f"{at}.module must be a module name, got {module!r}")
    try:
        found = importlib.util.find_spec(module)
    except (ImportError, ValueError) as e:
        found = None
        why = str(e)
    else:
        why = "not found"
    if found is None:
        raise LaunchError(f"{at}.module: no module {module!r} ({why})")
    try:
        spec = find_params(module)
    except Exception as e:  # noqa: BLE001 - whatever its import raises, named in the error
        raise LaunchError(
            f"{at}.module: importing {module!r} failed: {type(e).__name__}: {e}"
        ) from None
    if spec is None:
        raise LaunchError(
            f"{at}.module: {module!r} has no PARAMS dict to check the parameters against"
        )
    try:
        return as_spec(spec, f"{module}.PARAMS")
    except ParamError as e:
        raise LaunchError(f"{at}.module: {e}") from None


def _apply_sets(f: str, nodes: list[NodePlan], sets: Sequence[str]) -> None:
    """``--set node.param=value`` overrides, read by the parameter's type."""
    by_name = {n.name: n for n in nodes}
    for item in sets:
        target, sep, text = item.partition("=")
        gname, dot, pname = target.rpartition(".")
        if not sep or not dot:
            raise LaunchError(f"{f}: --set {item!r} must be node.param=value")
        n = by_name.get(gname)
        if n is None:
            raise LaunchError(f"{f}: --set {item!r}: no node {gname!r}")
        if n.param_spec is None:
            raise LaunchError(f"{f}: --set {item!r}: {gname!r} is a command, it has no parameters")
        if pname not in n.param_spec:
            raise LaunchError(
                f"{f}: --set {item!r}: node {gname!r} has no parameter {pname!r} "
                f"(known: {', '.join(sorted(n.param_spec))})"
            )
        try:
            n.params[pname] = parse_text(pname, n.param_spec[pname].kind, text)
            check_choice(pname, n.param_spec[pname], n.params[pname])
        except ParamError as e:
            raise LaunchError(f"{f}: --set {item!r}: {e}") from None


def _order(nodes: list[NodePlan], f: str) -> list[NodePlan]:
    """File order, except that a node starts after the providers of the services it requires;
    a cycle of required services, or a service nobody provides, is an error."""
    provider: dict[str, NodePlan] = {}
    for n in nodes:
        for s in n.provides:
            if s in provider:
                raise LaunchError(
                    f"{f}: {n.key}.provides: service {s!r} also provided by {provider[s].name}"
                )
            provider[s] = n
    for n in nodes:
        for s in n.requires:
            if s not in provider:
                raise LaunchError(f"{f}: {n.key}.requires: no node provides service {s!r}")
    done: set[str] = set()
    out: list[NodePlan] = []
    visiting: list[str] = []

    def visit(n: NodePlan) -> None:
        if n.name in done:
            return
        if n.name in visiting:
            cycle = visiting[visiting.index(n.name) :] + [n.name]
            raise LaunchError(
                f"{f}: {n.key}.requires: cycle of required services: {' -> '.join(cycle)}"
            )
        visiting.append(n.name)
        for s in n.requires:
            visit(provider[s])
        visiting.pop()
        done.add(n.name)
        out.append(n)

    for n in nodes:
        visit(n)
    return out


def validate(lf: LaunchFile, overrides: Sequence[str] = (), sets: Sequence[str] = ()) -> LaunchPlan:
    """A parsed launch file checked, with ``name=value`` argument overrides and
    ``node.param=value`` parameter overrides: every setting, topic and node block, each
    node's parameters against its module's ``PARAMS`` (types, choices, required ones), the
    services' order. Raises ``LaunchError`` naming the file, the node and the key."""
    f = str(lf.path)
    args = _override_args(lf, overrides)
    plan = LaunchPlan(path=lf.path, args=args, topics={}, nodes=[])
    _validate_settings(lf, args, plan)
    _validate_topics(lf, args, plan)
    if not lf.nodes:
        raise LaunchError(f"{f}: no [[node]] entries")
    _ensure_import_path()
    seen: dict[str, str] = {}
    for i, block in enumerate(lf.nodes):
        n = _validate_node(f, i, block, args, plan.ready_timeout, plan.hosts)
        if n is None:
            continue
        for name in n.names:
            if name in seen:
                raise LaunchError(f"{f}: {n.key}: duplicate node name {name!r} (also {seen[name]})")
            seen[name] = n.key
        plan.nodes.append(n)
    _apply_sets(f, plan.nodes, sets)
    for n in plan.nodes:
        if n.param_spec is not None:
            try:
                n.params = resolve(n.param_spec, n.params)
            except ParamError as e:
                arg = n.from_args.get(e.param or "")
                given = f" (the value of args.{arg})" if arg else ""
                raise LaunchError(f"{f}: {n.key}.params: {e}{given}") from None
    plan.nodes = _order(plan.nodes, f)
    # topics the launch file wires but does not declare default to lossless
    for n in plan.nodes:
        for t in n.wired():
            plan.topics.setdefault(t, {"policy": "lossless"})
    return plan


# --- step 3, build: the processes to start ------------------------------------------------------


def build(plan: LaunchPlan) -> LaunchSpec:
    """The processes of a checked launch file: each node's command line (``node_argv``)
    with its topics' policies, and how many lossless subscribers each publisher waits for."""
    expect: dict[str, int] = {}
    for n in plan.nodes:
        for t in n.subscribed():
            if plan.topics[t]["policy"] == "lossless":
                expect[t] = expect.get(t, 0) + len(n.names)
    on_hosts: dict[str, set] = {}
    for n in plan.nodes:
        for t in n.wired():
            on_hosts.setdefault(t, set()).add(n.host)
    # between hosts: tcp at the publisher's host (the launcher or the agent fills it in)
    across = {t for t, h in on_hosts.items() if len(h) > 1 and "bind" not in plan.topics[t]}
    remote = any(n.host for n in plan.nodes)
    procs = []
    for n in plan.nodes:
        for name in n.names:
            if n.module is not None:
                wired = sorted(n.wired())
                argv = node_argv(
                    n.module,
                    name,
                    n.params,
                    inputs=n.inputs,
                    outputs=n.outputs,
                    policies={t: plan.topics[t]["policy"] for t in wired},
                    expect={t: expect[t] for t in n.outputs.values() if expect.get(t)},
                    bind={
                        t: plan.topics[t].get("bind", f"tcp://{hosts.ADDRESS_MARK}:*")
                        for t in wired
                        if ("bind" in plan.topics[t] or t in across) and t in n.outputs.values()
                    },
                    hwm={t: plan.topics[t]["hwm"] for t in wired if "hwm" in plan.topics[t]},
                    # with other hosts, the keys reach every node as $REGOLAB_KEYS: each host
                    # has its own copy
                    keys=None if remote else plan.keys,
                    insecure=plan.insecure,
                )
                kind = "node"
            else:
                argv = list(n.command or [])
                if argv[0] in ("python", "python3"):
                    argv[0] = sys.executable  # the venv's, like the nodes
                kind = "command"
            procs.append(
                ProcSpec(
                    name=name,
                    group=n.name,
                    argv=argv,
                    kind=kind,
                    required=n.required,
                    respawn=n.respawn,
                    respawn_max=n.respawn_max,
                    ready_tcp=n.ready_tcp,
                    ready_timeout=n.ready_timeout,
                    env=dict(n.env),
                    cwd=n.cwd,
                    nice=n.nice,
                    host=n.host,
                    stop_last=n.stop_last,
                )
            )
    return LaunchSpec(
        path=plan.path,
        args=plan.args,
        topics=plan.topics,
        procs=procs,
        keys=plan.keys,
        insecure=plan.insecure,
        stop_timeout=plan.stop_timeout,
        run_dir=plan.run_dir,
        stall_timeout=plan.stall_timeout,
        hosts={h: plan.hosts[h] for h in sorted({n.host for n in plan.nodes if n.host})},
        host_timeout=plan.host_timeout,
    )


def load(
    path: str | os.PathLike, overrides: list[str] | None = None, sets: list[str] | None = None
) -> LaunchSpec:
    """Read and check a launch file with ``name=value`` argument overrides and
    ``node.param=value`` parameter overrides (parse, validate, build); raises ``LaunchError``."""
    return build(validate(parse(path), overrides or [], sets or []))


# --- running ----------------------------------------------------------------------------------

from .node import START_FD_ENV, set_parent_death_signal  # noqa: E402  (imported before any fork)
from .sched import set_nice  # noqa: E402


def _child_setup(sig: int, nice: int = 0) -> None:
    # runs in the child between fork and exec: die with the launcher, even by SIGKILL
    set_parent_death_signal(sig)
    if nice:
        # simulated hardware (drives, the CAN hub) keeps its timing on a loaded machine; a
        # priority it may not raise (not root): the default then
        set_nice(nice)


class _Proc:
    def __init__(self, spec: ProcSpec):
        self.spec = spec
        self.popen: subprocess.Popen | hosts.RemotePopen | None = None
        self.started = 0.0
        self.restarts = 0
        self.next_start: float | None = None
        self.done = False
        self.rc: int | None = None
        self.reader: threading.Thread | None = None
        self.last_line = ""  # its last output line: the reason of a failed start
        self.gate: int | None = None  # write end of its start pipe, until its turn

    @property
    def started_popen(self) -> subprocess.Popen | hosts.RemotePopen:
        """Its process, of one the launcher has started."""
        if self.popen is None:
            raise RuntimeError(f"{self.spec.name} has not been started")
        return self.popen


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
        self.hosts: dict[str, hosts.RemoteHost] = {}
        self.address = "127.0.0.1"  # this host's, as the other hosts reach it
        self.keys_dir: Path | None = Path(spec.keys) if spec.keys else None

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
        env = node_env(spec.env)
        env.update(
            {
                "REGOLAB_RUN_DIR": str(self.run_dir),
                "REGOLAB_PARENT_PID": str(os.getpid()),
                "REGOLAB_LAUNCHED": "1",
                "REGOLAB_LAUNCH_FILE": str(self.spec.path.absolute()),
            }
        )
        if "out" in self.spec.args:
            env["REGOLAB_OUT"] = str(self.spec.args["out"])
        if self.spec.hosts and self.keys_dir is not None:
            env["REGOLAB_KEYS"] = str(self.keys_dir.absolute())
        return env

    def _connect_hosts(self) -> None:
        """An agent on each other host (``hosts.RemoteHost``), the run's keys handed to it."""
        if not self.spec.hosts:
            return
        if self.keys_dir is None:
            from .keys import make_keys

            self.keys_dir = self.run_dir / "keys"
            make_keys(self.keys_dir, force=True)
        run_name = f"{socket.gethostname()}-{os.getpid()}"
        for name, hs in self.spec.hosts.items():
            h = hosts.RemoteHost(
                hs,
                self.run_dir,
                run_name,
                self.keys_dir,
                self.spec.stop_timeout,
                self.say,
                self.spec.host_timeout,
            )
            self.hosts[name] = h
            try:
                h.connect()
            except hosts.HostError as e:
                raise LaunchError(f"{self.spec.path}: {e}") from None
            if self.address == "127.0.0.1" and h.info.get("peer_address"):
                self.address = h.info["peer_address"]
            self.say(
                "launch",
                f"host {name}: agent pid {h.info.get('pid')} at {h.info.get('address')}, "
                f"run dir {h.info.get('run_dir')}",
            )

    def _start_remote(self, proc: _Proc) -> None:
        spec = proc.spec
        host = self.hosts[str(spec.host)]
        argv = list(spec.argv)
        if argv[0] == sys.executable:
            argv[0] = hosts.PYTHON_MARK  # that host's
        env = dict(spec.env)
        env["REGOLAB_LAUNCH_FILE"] = str(self.spec.path.absolute())
        if "out" in self.spec.args:
            env["REGOLAB_OUT"] = str(self.spec.args["out"])
        first = proc.popen is None
        try:
            if host.lost:
                self.say("launch", f"connecting to host {spec.host} again")
                host.connect(timeout=20.0)
            argv, files = hosts.ship_files(argv, spec.cwd, host.spec.sync)
            popen = host.start(spec.name, argv, env, spec.cwd, spec.nice, files)
        except hosts.HostError as e:
            if first:
                raise LaunchError(f"{self.spec.path}: {e}") from None
            # the host is not back yet: try again later, the run goes on meanwhile
            self.say("launch", f"{spec.name}: {e}; trying again in 5 s")
            proc.next_start = time.monotonic() + 5.0
            return
        proc.popen = popen
        proc.started = time.monotonic()
        proc.next_start = None
        proc.reader = threading.Thread(target=self._reader, args=(proc, popen.stdout), daemon=True)
        proc.reader.start()

    def _start(self, proc: _Proc, gated: bool = False) -> None:
        """Start ``proc``; ``gated``: a node that waits for ``_let_go`` before it starts
        (``node.wait_for_turn``)."""
        spec = proc.spec
        if spec.host is not None:
            self._start_remote(proc)
            return
        argv = [a.replace(hosts.ADDRESS_MARK, self.address) for a in spec.argv]
        sig = signal.SIGTERM if spec.kind == "node" else signal.SIGKILL
        env = self._env(spec)
        gate_r = None
        if gated:
            gate_r, proc.gate = os.pipe()
            env[START_FD_ENV] = str(gate_r)
        kw: dict[str, Any] = dict(
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            env=env,
            cwd=spec.cwd,
            pass_fds=() if gate_r is None else (gate_r,),
            preexec_fn=lambda: _child_setup(sig, spec.nice),
        )
        try:
            # all children in one process group of their own: Ctrl-C reaches only the launcher,
            # which then stops them in order
            proc.popen = subprocess.Popen(argv, process_group=self._pgid or 0, **kw)
            pgid = self._pgid or proc.popen.pid
        except (PermissionError, subprocess.SubprocessError):
            # the group is gone (all its members exited): this child starts a new one
            proc.popen = subprocess.Popen(argv, process_group=0, **kw)
            pgid = self._pgid = proc.popen.pid
        except FileNotFoundError as e:
            raise LaunchError(
                f"{self.spec.path}: {spec.name}: cannot start {spec.argv[0]!r}: {e.strerror}"
            ) from None
        finally:
            if gate_r is not None:
                os.close(gate_r)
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

    def _let_go(self, proc: _Proc) -> None:
        """It is ``proc``'s turn: a gated node goes on from ``wait_for_turn``."""
        if proc.gate is None:
            return
        try:
            os.write(proc.gate, b"1")
        except OSError:
            pass  # it has exited already: _wait_ready reports how
        os.close(proc.gate)
        proc.gate = None
        proc.started = time.monotonic()

    def _close_gates(self) -> None:
        """Nodes still waiting for their turn see the end of their pipe and exit."""
        for proc in self.procs:
            if proc.gate is not None:
                os.close(proc.gate)
                proc.gate = None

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
        if not hb or hb.get("pid") != proc.started_popen.pid:
            return False
        # "stopped" without ever "ready" is a node that failed at start (its Node closed on
        # the way out): _wait_ready reports the failure
        return hb.get("state") in ("ready", "stopping") or (
            hb.get("state") == "stopped"
            and (hb.get("was_ready", True) or proc.started_popen.poll() == 0)
        )

    def _wait_ready(self, proc: _Proc) -> None:
        spec = proc.spec
        deadline = time.monotonic() + spec.ready_timeout
        while not self._stopping:
            if self._is_ready(proc):
                self.say(
                    "launch",
                    f"{spec.name} ready (pid {proc.started_popen.pid}, "
                    f"{time.monotonic() - proc.started:.1f} s)",
                )
                return
            rc = proc.started_popen.poll()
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
            self._connect_hosts()
            # every local node at once, each waiting for its turn: their imports overlap
            for proc in self.procs:
                if proc.spec.kind == "node" and proc.spec.host is None:
                    self._start(proc, gated=True)
            for proc in self.procs:
                if self._stopping:
                    break
                if proc.popen is None:
                    self._start(proc)
                self._let_go(proc)
                self._wait_ready(proc)
            if not self._stopping:
                self.say("launch", f"all {len(self.procs)} process(es) up")
            self._supervise()
        except LaunchError as e:
            self.say("launch", f"ERROR {e}")
            self._status = self._status or 1
        finally:
            self._stop_all()
            for host in self.hosts.values():
                host.close()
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
        if getattr(proc.popen, "lost", False):
            # its host went away: it starts again there when the host is back, whatever
            # its kind (a replica's unanswered work is sent again by its scheduler)
            proc.restarts = min(proc.restarts, 3)
            delay = min(1.0 * 2**proc.restarts, 10.0)
            proc.next_start = now + delay
            self.say("launch", f"{spec.name} lost with host {spec.host}; again in {delay:.0f} s")
            return
        self.say("launch", f"{spec.name} exited with status {rc}")
        why = watchdog.ended(self.run_dir, spec.name, proc.started_popen.pid) if rc != 0 else None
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
        for host in self.hosts.values():
            host.signal_all(sig)

    def _stop_all(self) -> None:
        self._stopping = True
        self._close_gates()
        if self._stop_reason:
            self.say("launch", f"stopping: {self._stop_reason}")
            try:  # the report node says in report.json why the run ended
                watchdog.write_stop(self.run_dir, self._stop_reason, self._status)
            except OSError:
                pass

        # in waves: nodes first, then `stop_last` nodes (a simulated drive), then external
        # commands (a CAN hub, say): each wave's last words (a master's quick stop, a lossless
        # flush) still have their drives and their bus while they stop
        def wave_of(p: _Proc) -> int:
            return 2 if p.spec.kind == "command" else int(p.spec.stop_last)

        for k in (0, 1):  # the commands' wave is the signalling below
            wave = [p for p in self._alive() if wave_of(p) == k]
            if not wave or not any(wave_of(p) > k for p in self._alive()):
                continue
            for p in wave:
                try:
                    p.started_popen.send_signal(signal.SIGINT)  # on its host
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + self.spec.stop_timeout[0]
            while any(p.started_popen.poll() is None for p in wave) and time.monotonic() < deadline:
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
    ap.add_argument(
        "--check",
        action="store_true",
        help="check the launch file and every node's parameters against its PARAMS (types, "
        "choices, required ones), print the command lines, start nothing",
    )
    a = ap.parse_intermixed_args(argv)
    try:
        spec = load(a.file, a.overrides, a.set)
    except LaunchError as e:
        print(f"regolab launch: {e}", file=sys.stderr)
        return 2
    if a.check:
        for p in spec.procs:
            print(f"{p.name}: {' '.join(p.argv)}")
        print(f"{a.file}: {len(spec.procs)} process(es), every parameter checked", file=sys.stderr)
        return 0
    return Launcher(spec, a.run_dir).run()
