"""``[hosts]`` and ``host`` in a launch file, checked before anything starts (no root, no
process): a node on an unknown host, a host table without its address, the hosts of an
included file, and which topics go on tcp (those wired across hosts) and which stay on ipc."""

from __future__ import annotations

import json

import pytest

from nodes.runtime import hosts
from nodes.runtime.launch import LaunchError, load

HOST = '[hosts.b]\naddress = "192.0.2.7"\ncheckout = "/srv/regolab"\nsync = ["${out}/tiles"]\n'
NODES = """
[args]
out = "o"
[[node]]
name = "talker"
module = "tests.runtime.fixtures.rl_talker"
outputs = {out = "across"}
[[node]]
name = "local_talker"
module = "tests.runtime.fixtures.rl_talker"
outputs = {out = "here"}
[[node]]
name = "near"
module = "tests.runtime.fixtures.rl_listener"
inputs = {in = "here"}
[[node]]
name = "far"
module = "tests.runtime.fixtures.rl_listener"
host = "b"
params = {log = "${out}/far.jsonl"}
inputs = {in = "across"}
"""


def binds(argv: list[str]) -> dict:
    return dict(argv[i + 1].split("=", 1) for i, a in enumerate(argv) if a == "--bind")


def test_topics_across_hosts_go_on_tcp_and_the_others_stay_on_ipc(tmp_path):
    f = tmp_path / "lab.toml"
    f.write_text(HOST + NODES)
    spec = load(f)
    procs = {p.name: p for p in spec.procs}
    assert procs["far"].host == "b" and procs["talker"].host is None
    assert binds(procs["talker"].argv) == {"across": f"tcp://{hosts.ADDRESS_MARK}:*"}
    assert binds(procs["local_talker"].argv) == {}
    assert "--keys" not in procs["talker"].argv  # each host's copy comes as $REGOLAB_KEYS
    assert set(spec.hosts) == {"b"} and spec.hosts["b"].sync == ["o/tiles"]
    params = json.loads(procs["far"].argv[procs["far"].argv.index("--params-json") + 1])
    assert params["log"] == "o/far.jsonl"


def test_a_node_on_an_unknown_host_is_refused_naming_the_declared_ones(tmp_path):
    f = tmp_path / "lab.toml"
    f.write_text(HOST + NODES.replace('host = "b"', 'host = "c"'))
    with pytest.raises(
        LaunchError, match=r"\(far\)\.host = 'c': not a host of \[hosts\] \(declared: b\)"
    ):
        load(f)


def test_a_host_without_its_address_or_with_an_unknown_key_is_refused(tmp_path):
    f = tmp_path / "lab.toml"
    f.write_text(HOST.replace('address = "192.0.2.7"\n', "") + NODES)
    with pytest.raises(LaunchError, match=r"hosts\.b\.address is required"):
        load(f)
    f.write_text(HOST + "port = 22\n" + NODES)
    with pytest.raises(LaunchError, match=r"hosts\.b: unknown key\(s\) \['port'\]"):
        load(f)


def test_an_included_files_hosts_reach_the_including_file(tmp_path):
    (tmp_path / "hosts.toml").write_text(HOST + '[[node]]\nname = "x"\ncommand = ["true"]\n')
    f = tmp_path / "lab.toml"
    f.write_text(NODES + '[[include]]\nfile = "hosts.toml"\nnodes = []\n')
    assert load(f).hosts["b"].address == "192.0.2.7"


def test_files_named_by_a_remote_nodes_parameters_travel_with_it(tmp_path):
    plan = tmp_path / "plan.json"
    plan.write_text('{"z": 1}')
    argv = ["py", "-m", "m", "--params-json", json.dumps({"plan": str(plan), "out": str(tmp_path)})]
    out, files = hosts.ship_files(argv)
    params = json.loads(out[4])
    rel = str(plan).lstrip("/")
    assert params == {"plan": f"{hosts.FILES_MARK}/{rel}", "out": str(tmp_path)}
    assert hosts.decode_file(files[rel]) == b'{"z": 1}' and len(files) == 1


def test_a_file_under_a_synced_folder_stays_a_path_of_that_host(tmp_path):
    """The host's ``sync`` brings it there at the same path, and later versions too: shipped
    once with the node, a tile index would stand there without its tiles."""
    tiles = tmp_path / "tiles"
    tiles.mkdir()
    (tiles / "index.json").write_text("{}")
    plan = tmp_path / "plan.json"
    plan.write_text("{}")
    params = {"index": str(tiles / "index.json"), "plan": str(plan)}
    argv = ["py", "-m", "m", "--params-json", json.dumps(params)]
    out, files = hosts.ship_files(argv, synced=[str(tiles)])
    shipped = json.loads(out[4])
    assert shipped["index"] == params["index"]
    assert shipped["plan"].startswith(hosts.FILES_MARK) and list(files) == [str(plan).lstrip("/")]
