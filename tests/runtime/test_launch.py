"""The launcher with real processes: order, ready, required, respawn, validation, no orphans."""

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
from rt_helpers import PY, alive, env, launch, node_pids, read_log, wait_for

from nodes.runtime.launch import (
    LAUNCHER_VARS,
    PROJECT_ROOT,
    LaunchError,
    load,
    main,
    node_argv,
    node_env,
)
from nodes.runtime.node import parse_argv

LAUNCH_DIR = Path(__file__).resolve().parents[2] / "launch"

CHAIN = """
[args]
n = 20
log = "{log}"

[topics]
"chat" = "lossless"

[[node]]
name = "talker"
module = "rl_talker"
params = {{count = "${{n}}"}}
outputs = {{out = "chat"}}

[[node]]
name = "listener"
module = "rl_listener"
required = true
params = {{expect = "${{n}}", log = "${{log}}"}}
inputs = {{in = "chat"}}
"""


def test_chain_publisher_first_loses_nothing(tmp_path):
    log = tmp_path / "l.log"
    rc, out = launch(CHAIN.format(log=log), tmp_path, "n=50")
    assert rc == 0, out
    # the talker started (and was ready) before the listener existed: the launcher's
    # expected-subscriber count held its first message back
    assert [r["seq"] for r in read_log(log)] == list(range(50)), out
    assert "talker | " in out or "talker ready" in out
    assert out.index("talker ready") < out.index("listener ready")


def test_sending_before_ready_does_not_deadlock(tmp_path):
    log = tmp_path / "l.log"
    rc, out = launch(CHAIN.format(log=log), tmp_path, "n=5", "--set", "talker.skip_ready=true")
    assert rc == 0, out
    assert [r["seq"] for r in read_log(log)] == list(range(5))


def test_replicas_set_override_and_prefixes(tmp_path):
    logs = tmp_path / "w.log"
    toml = f"""
[topics]
jobs = "work"
[[node]]
name = "worker"
module = "rl_listener"
replicas = 2
params = {{log = "{logs}", work_s = 0.01}}
inputs = {{in = "jobs"}}
[[node]]
name = "sched"
module = "rl_talker"
required = true
params = {{count = 5, linger = false}}
outputs = {{out = "jobs"}}
"""
    rc, out = launch(toml, tmp_path, "--set", "sched.count=30")
    assert rc == 0, out
    assert "worker.0 ready" in out and "worker.1 ready" in out
    got = wait_for(lambda: len(read_log(logs)) >= 30 and read_log(logs), 10)
    assert sorted(r["fields"]["n_items"] for r in got) == list(range(30))


def test_required_failure_stops_everything_nonzero(tmp_path):
    toml = """
[[node]]
name = "bystander"
module = "rl_listener"
params = {tick = 0.1}
[[node]]
name = "failing"
module = "rl_talker"
required = true
params = {count = 1, exit_code = 4}
"""
    rc, out = launch(toml, tmp_path)
    assert rc == 4, out
    assert "required node failing exited with status 4" in out
    for name, pid in node_pids(tmp_path / "run").items():
        assert not alive(pid), f"{name} (pid {pid}) still alive"


def test_respawn_with_backoff(tmp_path):
    log = tmp_path / "r.log"
    toml = f"""
[[node]]
name = "crashy"
module = "rl_listener"
respawn = true
respawn_max = 2
params = {{crash_after = 1, log = "{log}"}}
inputs = {{in = "chat"}}
[[node]]
name = "talker"
module = "rl_talker"
params = {{count = 40, period = 0.25, linger = true}}
outputs = {{out = "chat"}}
"""
    p = launch(toml, tmp_path, wait=False)
    ok = wait_for(lambda: len(read_log(log)) >= 2, 60)
    p.send_signal(signal.SIGINT)
    out, _ = p.communicate(timeout=60)
    assert ok, out
    assert "crashy exited with status 3" in out and "respawning crashy (restart 1)" in out
    assert "will respawn in 0.5 s" in out


@pytest.mark.parametrize(
    "sig, expect_rc", [(signal.SIGINT, 130), (signal.SIGTERM, 128 + signal.SIGTERM)]
)
def test_launcher_signal_leaves_no_orphans(tmp_path, sig, expect_rc):
    toml = """
stop_timeout = [1, 1]
[[node]]
name = "a"
module = "rl_listener"
[[node]]
name = "stubborn"
module = "rl_listener"
params = {ignore_term = true}
[[node]]
name = "sleeper"
command = ["python", "-c", "import time; time.sleep(600)"]
"""
    p = launch(toml, tmp_path, wait=False)
    run = tmp_path / "run"
    assert wait_for(lambda: len(node_pids(run)) == 3, 60)
    pids = node_pids(run)
    time.sleep(0.5)
    p.send_signal(sig)
    out, _ = p.communicate(timeout=60)
    assert p.returncode == expect_rc, out
    assert "sending SIGKILL to stubborn" in out or "sending SIGTERM to stubborn" in out
    for name, pid in pids.items():
        assert not alive(pid), f"{name} (pid {pid}) survived the launcher"


def test_launcher_sigkill_children_exit_by_themselves(tmp_path):
    toml = """
[[node]]
name = "a"
module = "rl_listener"
[[node]]
name = "sleeper"
command = ["python", "-c", "import time; time.sleep(600)"]
"""
    p = launch(toml, tmp_path, wait=False)
    run = tmp_path / "run"
    assert wait_for(lambda: len(node_pids(run)) == 2, 60)
    pids = node_pids(run)
    p.kill()
    p.wait(10)
    assert wait_for(lambda: not any(alive(pid) for pid in pids.values()), 15), pids


def test_external_command_ready_tcp(tmp_path):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    toml = f"""
[args]
can_port = {port}
[[node]]
name = "can"
command = ["python", "-m", "can_remote", "-H", "127.0.0.1", "-p", "${{can_port}}",
           "-i", "virtual", "-c", "0"]
ready_tcp = "127.0.0.1:${{can_port}}"
[[node]]
name = "probe"
required = true
command = ["python", "-c",
           "import socket; socket.create_connection(('127.0.0.1', {port}), 2).close()"]
"""
    rc, out = launch(toml, tmp_path)
    assert rc == 0, out
    assert "can ready" in out and "probe exited with status 0" in out


@pytest.mark.parametrize("stop_last", [True, False])
def test_a_stop_last_node_outlives_the_others_stop(tmp_path, stop_last):
    """A master whose shutdown takes a second (its last words to the drives) and a drive:
    with ``stop_last`` the drive is stopped only after the master has exited; without, both
    are stopped at once and the drive is gone while the master still talks to it."""
    master, drive = tmp_path / "master.exit", tmp_path / "drive.exit"
    toml = f"""
stop_timeout = [10, 3]
[[node]]
name = "master"
module = "rl_listener"
params = {{linger_s = 1.0, exit_log = "{master}"}}
[[node]]
name = "drive"
module = "rl_listener"
stop_last = {str(stop_last).lower()}
params = {{exit_log = "{drive}"}}
[[node]]
name = "run"
required = true
command = ["python", "-c", "import time; time.sleep(1.0)"]
"""
    rc, out = launch(toml, tmp_path)
    assert rc == 0, out
    t_master, t_drive = float(master.read_text()), float(drive.read_text())
    if stop_last:
        assert t_drive > t_master, out
    else:
        assert t_drive < t_master - 0.5, out


def test_nodes_that_read_each_other_stop_together_without_waiting_on_each_other(tmp_path):
    """Two nodes, each the other's lossless subscriber (as the motion node and the camera
    are), stopped at the same moment: each closes its inputs before it flushes its outputs,
    so neither flush waits for an acknowledgement the other, flushing too, never sends."""
    toml = """
stop_timeout = [10, 3]
[topics]
"a" = "lossless"
"b" = "lossless"
[[node]]
name = "ping"
module = "rl_talker"
params = {count = 3, linger = true}
inputs = {in = "b"}
outputs = {out = "a"}
[[node]]
name = "pong"
module = "rl_talker"
params = {count = 3, linger = true}
inputs = {in = "a"}
outputs = {out = "b"}
[[node]]
name = "run"
required = true
command = ["python", "-c", "import time; time.sleep(1.5)"]
"""
    rc, out = launch(toml, tmp_path)
    assert rc == 0, out
    assert "did not take the last messages" not in out, out


def test_ready_timeout_names_the_node(tmp_path):
    toml = """
[[node]]
name = "mute"
command = ["python", "-c", "import time; time.sleep(600)"]
ready_tcp = "127.0.0.1:1"
ready_timeout = 1
"""
    rc, out = launch(toml, tmp_path)
    assert rc != 0
    assert "node 'mute' did not report ready within 1 s" in out


BROKEN = [
    ("[[node]\nname = 'x'", "TOML syntax"),
    (
        "[[node]]\nname = 'x'\nmodule = 'rl_talker'\nstop_last = 'yes'",
        "node[0] (x).stop_last must be true or false",
    ),
    (
        "[[node]]\nname = 'x'\nmodule = 'no_such_module_zz'",
        "node[0] (x).module: no module 'no_such_module_zz'",
    ),
    (
        "[[node]]\nname = 'x'\nmodule = 'rl_talker'\nparams = {bogus = 1}",
        "node[0] (x).params: unknown parameter 'bogus'",
    ),
    (
        "[[node]]\nname = 'x'\nmodule = 'rl_talker'\nparams = {count = 'many'}",
        "parameter 'count' must be int",
    ),
    (
        "[[node]]\nname = 'x'\nmodule = 'rl_talker'\n[[node]]\nname = 'x'\nmodule = 'rl_talker'",
        "duplicate node name 'x'",
    ),
    (
        "[[node]]\nname = 'x'\nmodule = 'rl_talker'\nreplicas = 2\n"
        "[[node]]\nname = 'x.1'\nmodule = 'rl_talker'",
        "duplicate node name 'x.1'",
    ),
    (
        "[[node]]\nname = 'a'\nmodule = 'rl_talker'\nprovides = ['s1']\nrequires = ['s2']\n"
        "[[node]]\nname = 'b'\nmodule = 'rl_talker'\nprovides = ['s2']\nrequires = ['s1']",
        "cycle of required services: a -> b -> a",
    ),
    (
        "[[node]]\nname = 'a'\nmodule = 'rl_talker'\nparams = {count = '${nope}'}",
        "unknown argument ${nope}",
    ),
    (
        "[topics]\nt = 'sometimes'\n[[node]]\nname = 'a'\nmodule = 'rl_talker'",
        "policy 'sometimes' is not one of",
    ),
    ("[[node]]\nname = 'a'\nmodule = 'rl_talker'\nrespwan = true", "unknown key(s) ['respwan']"),
    (
        "ready_timeout = 'soon'\n[[node]]\nname = 'a'\nmodule = 'rl_talker'",
        "ready_timeout must be a number of seconds > 0, got 'soon'",
    ),
    (
        "stop_timeout = [5, 'x']\n[[node]]\nname = 'a'\nmodule = 'rl_talker'",
        "stop_timeout must be [after SIGINT, after SIGTERM] in s",
    ),
    (
        "[[node]]\nname = 'a'\nmodule = 'rl_talker'\nrespawn_max = -1",
        "node[0] (a).respawn_max must be an integer >= 0, got -1",
    ),
    (
        "[topics]\nt = {policy = 'lossless', bind = 'tcp://0.0.0.0:*'}\n"
        "[[node]]\nname = 'a'\nmodule = 'rl_talker'",
        "is reachable from other hosts: set keys",
    ),
]


@pytest.mark.parametrize("text, message", BROKEN)
def test_broken_launch_file_fails_before_starting(tmp_path, text, message):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(LaunchError) as e:
        load(f)
    assert str(f) in str(e.value) and message in str(e.value)


def test_broken_overrides(tmp_path):
    f = tmp_path / "ok.toml"
    f.write_text(
        "[args]\nn = 3\n[[node]]\nname = 'a'\nmodule = 'rl_talker'\nparams = {count = '${n}'}"
    )
    assert "count" in load(f, ["n=5"]).procs[0].argv[-1] or True
    assert '"count": 5' in " ".join(load(f, ["n=5"]).procs[0].argv)
    with pytest.raises(LaunchError, match="args.n: parameter 'n': cannot read 'x' as int"):
        load(f, ["n=x"])
    with pytest.raises(LaunchError, match="args.m: no such argument"):
        load(f, ["m=1"])
    with pytest.raises(LaunchError, match="node 'a' has no parameter 'size2'"):
        load(f, [], ["a.size2=1"])
    # and through the CLI: exit 2, nothing started
    r = subprocess.run(
        [PY, "-m", "nodes.runtime.cli", "launch", str(f), "--set", "a.count=x"],
        env=env(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "cannot read 'x' as int" in r.stderr and str(f) in r.stderr


def test_curve_topic_through_the_launcher(tmp_path):
    from nodes.runtime.keys import make_keys

    make_keys(tmp_path / "keys")
    log = tmp_path / "l.log"
    toml = f"""
keys = "{tmp_path / "keys"}"
[topics]
sec = {{policy = "lossless", bind = "tcp://0.0.0.0:*"}}
[[node]]
name = "listener"
module = "rl_listener"
required = true
params = {{expect = 5, log = "{log}"}}
inputs = {{in = "sec"}}
[[node]]
name = "talker"
module = "rl_talker"
params = {{count = 5}}
outputs = {{out = "sec"}}
"""
    rc, out = launch(toml, tmp_path)
    assert rc == 0, out
    assert [r["seq"] for r in read_log(log)] == list(range(5))
    pubs = [p for p in (tmp_path / "run" / "topics").rglob("*.json")]
    assert not pubs  # unregistered at exit


# --- [[include]]: another launch file's nodes -------------------------------------------------

BASE = """
ready_timeout = 77
[args]
n = 20
log = "{log}"
only_here = "base"
[topics]
"chat" = "lossless"
"spare" = "latest"
[[node]]
name = "talker"
module = "rl_talker"
params = {{count = "${{n}}"}}
outputs = {{out = "chat"}}
[[node]]
name = "listener"
module = "rl_listener"
required = true
params = {{expect = "${{n}}", log = "${{log}}"}}
inputs = {{in = "chat"}}
[[node]]
name = "left_out"
module = "rl_listener"
ready_timeout = 5
params = {{log = "${{only_here}}.log"}}
"""


def _include_files(tmp_path, nodes='["talker", "listener"]'):
    log = tmp_path / "l.log"
    (tmp_path / "sub").mkdir(exist_ok=True)
    (tmp_path / "sub" / "base.toml").write_text(BASE.format(log=tmp_path / "base.log"))
    top = tmp_path / "top.toml"
    top.write_text(f"""
[args]
n = 7
log = "{log}"
[topics]
[[include]]
file = "sub/base.toml"
nodes = {nodes}
[[node]]
name = "first"
module = "rl_talker"
params = {{count = 0}}
""")
    return top, log


def test_include_takes_the_named_nodes_with_this_files_args(tmp_path):
    top, log = _include_files(tmp_path)
    spec = load(top)
    # this file's nodes first, then the included ones in their file's order; left_out is not taken
    assert [p.name for p in spec.procs] == ["first", "talker", "listener"]
    # this file's args win, the included file's others are there with their defaults
    assert spec.args["n"] == 7 and spec.args["log"] == str(log) and spec.args["only_here"] == "base"
    assert spec.topics["chat"] == {"policy": "lossless"} and spec.topics["spare"] == {
        "policy": "latest"
    }
    # an included node keeps its file's ready_timeout; this file's own the default
    assert [p.ready_timeout for p in spec.procs] == [60.0, 77.0, 77.0]
    talker = " ".join(spec.procs[1].argv)
    assert '"count": 7' in talker and "--expect chat=1" in talker
    assert '"count": 9' in " ".join(load(top, ["n=9"]).procs[1].argv)  # overrides reach them
    assert '"count": 3' in " ".join(load(top, [], ["talker.count=3"]).procs[1].argv)
    assert [p.name for p in load(top.parent / "sub" / "base.toml").procs] == [
        "talker",
        "listener",
        "left_out",
    ]
    # and a run: the included listener gets all of the included talker's 7 messages
    rc, out = launch(top.read_text(), tmp_path)  # written beside top.toml
    assert rc == 0, out
    assert [r["seq"] for r in read_log(log)] == list(range(7)), out
    assert "left_out" not in out


def test_include_of_every_node_and_own_policy_wins(tmp_path):
    top, _ = _include_files(tmp_path, nodes="[]")
    text = (
        top.read_text()
        .replace("nodes = []\n", "")
        .replace("[topics]\n", '[topics]\n"spare" = "lossless"\n')
    )
    top.write_text(text)
    spec = load(top)
    assert [p.name for p in spec.procs] == ["first", "talker", "listener", "left_out"]
    assert spec.procs[3].ready_timeout == 5.0  # its own wins
    assert spec.topics["spare"] == {"policy": "lossless"}
    assert '"log": "base.log"' in " ".join(spec.procs[3].argv)


INCLUDE_BROKEN = [
    (
        '[[include]]\nfile = "base.toml"\nnodes = ["talker", "nobody"]',
        "include[0].nodes: base.toml has no node(s) ['nobody'] "
        "(it has: talker, listener, left_out)",
    ),
    ('[[include]]\nfile = "missing.toml"', "missing.toml: cannot read"),
    ('[[include]]\nfile = "base.toml"\nwhen = true', "include[0]: unknown key(s) ['when']"),
    ('[[include]]\nnodes = ["talker"]', "include[0].file must be the path of a launch file"),
    ('[[include]]\nfile = "bad.toml"', "include cycle"),
    (
        '[[include]]\nfile = "base.toml"\nnodes = ["talker"]\n'
        '[[node]]\nname = "talker"\nmodule = "rl_talker"',
        "duplicate node name 'talker'",
    ),
    (
        '[[include]]\nfile = "base.toml"\nnodes = ["talker"]\n[args]\nn = "many"',
        "node[0] (talker, included from",
    ),
]


@pytest.mark.parametrize("text, message", INCLUDE_BROKEN)
def test_broken_include_fails_before_starting(tmp_path, text, message):
    (tmp_path / "base.toml").write_text(BASE.format(log=tmp_path / "base.log"))
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(LaunchError) as e:
        load(f)
    assert str(f) in str(e.value) and message in str(e.value), str(e.value)


def test_the_shipped_launch_files_check(tmp_path):
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    for name in ("pel_scan.toml", "acquire.toml", "descent.toml", "reprocess.toml"):
        spec = load(root / "launch" / name)
        assert spec.procs, name
    spec = load(root / "launch" / "reprocess.toml", ["acq=/a", "out=/b", "replicas=3"])
    names = [p.name for p in spec.procs]
    assert names == [
        "play",
        "report",
        "site",
        "fusion",
        "stereo.0",
        "stereo.1",
        "stereo.2",
        "stereo_scheduler",
        "orientation",
        "lander_camera",
    ]
    # reprocess.toml has no recorder (the live run's adds subscribers, so --expect counts)
    pel = {
        p.name: p
        for p in load(
            root / "launch" / "pel_scan.toml", ["out=/b", "replicas=3", "record=false"]
        ).procs
    }
    for p in spec.procs[1:]:  # the same processes as the live chain's, with the same parameters
        assert p.argv == pel[p.name].argv and p.ready_timeout == pel[p.name].ready_timeout, p.name
    play = " ".join(spec.procs[0].argv)
    assert "--expect camera/frames=2" in play and "--expect motion/events=2" in play


def test_enabled_false_leaves_a_block_out(tmp_path):
    f = tmp_path / "e.toml"
    f.write_text(
        '[args]\nviewer = false\n[[node]]\nname = "talker"\nmodule = "rl_talker"\n'
        '[[node]]\nname = "listener"\nmodule = "rl_listener"\nenabled = "${viewer}"\n'
        'inputs = {in = "chat"}\n'
    )
    assert [p.name for p in load(f).procs] == ["talker"]
    assert [p.name for p in load(f, ["viewer=true"]).procs] == ["talker", "listener"]
    f.write_text('[[node]]\nname = "talker"\nmodule = "rl_talker"\nenabled = "yes"\n')
    with pytest.raises(LaunchError, match=r"talker\).enabled must be true or false"):
        load(f)


@pytest.mark.parametrize(
    # campaign.toml is regolab campaign's (nodes/campaign.py; tests/hosts/test_campaign.py)
    "name",
    sorted(p.name for p in LAUNCH_DIR.glob("*.toml") if p.name != "campaign.toml"),
)
def test_every_shipped_launch_file_passes_check(name, capsys):
    assert main([str(LAUNCH_DIR / name), "--check"]) == 0
    out = capsys.readouterr()
    assert "every parameter checked" in out.err, out.err
    assert " -m " in out.out  # the command lines of its nodes


@pytest.mark.parametrize(
    "overrides, message",
    [
        (
            ["model=9"],
            "(testbed).params: parameter 'model' = 9 is not one of 1, 2, 3, 4, 5 "
            "(the value of args.model)",
        ),
        (
            ["scale=huge"],
            "(testbed).params: parameter 'scale' = 'huge' is not one of 'small', 'medium', 'full' "
            "(the value of args.scale)",
        ),
        (
            ["--set", "stereo.census_variant=median"],
            "--set 'stereo.census_variant=median': parameter 'census_variant' = 'median' is not "
            "one of 'center', 'mean'",
        ),
        (
            ["--set", "report.until=never"],
            "parameter 'until' = 'never' is not one of 'descent', 'tiles', 'dem'",
        ),
    ],
)
def test_check_refuses_a_parameter_its_node_does_not_allow(overrides, message, capsys):
    """Checked against the node's PARAMS before anything starts (the node itself would
    refuse it only once the chain was up to it)."""
    assert main([str(LAUNCH_DIR / "pel_scan.toml"), *overrides, "--check"]) == 2
    err = capsys.readouterr().err
    assert str(LAUNCH_DIR / "pel_scan.toml") in err and message in err, err


def test_node_argv_is_read_back_by_the_node_as_given(tmp_path):
    argv = node_argv(
        "nodes.stereo",
        "stereo.1",
        {"relief": 0.2, "threads": 2},
        inputs={"pairs": "stereo/pairs", "more": ["a", "b@tcp://10.0.0.2:5555"]},
        outputs={"depth": "stereo/depth"},
        policies={"stereo/pairs": "work", "stereo/depth": "lossless"},
        expect={"stereo/depth": 3},
        bind={"stereo/depth": "tcp://0.0.0.0:*"},
        hwm={"stereo/pairs": 4},
        server_keys={"b": "KEY"},
        keys=tmp_path,
        insecure=True,
        run_dir=tmp_path / "run",
        extra=["--log-level", "DEBUG"],
        python="py",
    )
    assert argv[:3] == ["py", "-m", "nodes.stereo"]
    a = parse_argv("stereo", {}, argv[3:])  # the node's own parser
    assert a.name == "stereo.1" and json.loads(a.params_json) == {"relief": 0.2, "threads": 2}
    assert a.input == ["pairs=stereo/pairs", "more=a", "more=b@tcp://10.0.0.2:5555"]
    assert a.output == ["depth=stereo/depth"] and a.expect == ["stereo/depth=3"]
    assert a.policy == ["stereo/pairs=work", "stereo/depth=lossless"]
    assert a.bind == ["stereo/depth=tcp://0.0.0.0:*"] and a.hwm == ["stereo/pairs=4"]
    assert a.server_key == ["b=KEY"] and a.keys == str(tmp_path) and a.insecure
    assert a.run_dir == str(tmp_path / "run") and a.log_level == "DEBUG"


def test_node_env_leaves_out_an_outer_launchers_variables():
    outer = {"PATH": "/bin", "PYTHONPATH": "/x", "REGOLAB_RUN_DIR": "/old", "REGOLAB_OUT": "/o"}
    e = node_env({"A": "1"}, pythonpath=["/f"], base={**outer, "REGOLAB_LAUNCHED": "1"})
    assert e["PYTHONPATH"].split(os.pathsep) == [str(PROJECT_ROOT), "/f", "/x"]
    assert not set(LAUNCHER_VARS) & set(e)
    assert e["A"] == "1" and e["PATH"] == "/bin" and e["PYTHONUNBUFFERED"] == "1"
