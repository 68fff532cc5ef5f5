"""Typed parameters and the node command line (no sockets needed for these)."""

import subprocess

import pytest
from rt_helpers import PY, env

from nodes.runtime.params import ParamError, parse_text, resolve

SPEC = {
    "path": (str, None),
    "n": (int, 3),
    "scale": (float, 1.0),
    "on": (bool, False),
    "cams": (list, []),
    "opts": (dict, {}),
}


def test_resolve_typed_and_text_overrides():
    p = resolve(
        SPEC, {"path": "a", "scale": 2}, {"n": "0x10", "on": "yes", "cams": '["cam0", "cam1"]'}
    )
    assert p == {
        "path": "a",
        "n": 16,
        "scale": 2.0,
        "on": True,
        "cams": ["cam0", "cam1"],
        "opts": {},
    }
    assert isinstance(p["scale"], float)


@pytest.mark.parametrize(
    "typed, text, match",
    [
        ({}, {}, "required parameter\\(s\\) not set: path"),
        ({"path": "a", "nn": 1}, {}, "unknown parameter 'nn'"),
        ({"path": "a", "n": 1.5}, {}, "'n' must be int, got float"),
        ({"path": "a", "n": True}, {}, "'n' must be int, got bool"),
        ({"path": "a"}, {"on": "maybe"}, "cannot read 'maybe' as bool"),
        ({"path": "a"}, {"cams": "cam0"}, "cannot read 'cam0' as list"),
    ],
)
def test_bad_params_are_named(typed, text, match):
    with pytest.raises(ParamError, match=match):
        resolve(SPEC, typed, text)


def test_parse_text_float():
    assert parse_text("x", float, "1e-3") == 0.001


def test_node_cli_help_lists_params_and_bad_param_fails():
    r = subprocess.run(
        [PY, "-m", "rl_talker", "--help"], env=env(), capture_output=True, text=True, timeout=60
    )
    assert (
        r.returncode == 0
        and "count (int, default 10)" in r.stdout
        and "--input PORT=TOPIC" in r.stdout
    )
    r = subprocess.run(
        [PY, "-m", "rl_talker", "-p", "count=lots"],
        env=env(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode != 0 and "parameter 'count': cannot read 'lots' as int" in r.stderr


def test_regolab_keys(tmp_path):
    r = subprocess.run(
        [PY, "-m", "nodes.runtime.cli", "keys", str(tmp_path / "k")],
        env=env(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0
    for f in (
        "server.key",
        "server.key_secret",
        "client.key",
        "client.key_secret",
        "authorized/client.key",
    ):
        assert (tmp_path / "k" / f).is_file()
    assert oct((tmp_path / "k" / "server.key_secret").stat().st_mode & 0o777) == "0o600"
