"""Typed parameters and the node command line (no sockets needed for these)."""

import subprocess
from dataclasses import dataclass

import pytest
from rt_helpers import PY, env

from nodes.runtime.params import (
    Param,
    ParamError,
    dataclass_params,
    help_lines,
    make_settings,
    param,
    parse_text,
    resolve,
)

SPEC: dict[str, tuple] = {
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


CHOSEN = {
    "mode": Param(str, "a", "how", choices=("a", "b")),
    "layers": Param(list, [], "which", choices=("x", "y")),
    "gap": Param(float, 0.5, "a gap", unit="m"),
}


def test_choices_are_checked_naming_the_parameter_the_value_and_what_is_allowed():
    assert resolve(CHOSEN, {"mode": "b", "layers": ["y", "x"]})["layers"] == ["y", "x"]
    with pytest.raises(ParamError, match=r"^n1: parameter 'mode' = 'c' is not one of 'a', 'b'$"):
        resolve(CHOSEN, {"mode": "c"}, where="n1")
    with pytest.raises(ParamError, match=r"parameter 'layers' has 'z', not one of 'x', 'y'"):
        resolve(CHOSEN, None, {"layers": '["x", "z"]'})
    with pytest.raises(ParamError, match=r"parameter 'default' = 'c' is not one of 'a', 'b'"):
        Param(str, "c", choices=("a", "b"))  # a declaration whose default it does not allow


def test_help_lines_show_type_unit_default_help_and_choices():
    assert help_lines(CHOSEN) == [
        "  mode (str, default 'a') how [one of 'a', 'b']",
        "  layers (list, default []) which [one of 'x', 'y']",
        "  gap (float, m, default 0.5) a gap",
    ]


@dataclass(frozen=True)
class Window:
    sigma: float = param(0.6, "blur", unit="px")
    size: tuple[int, int] = param((9, 7), "width, height")
    variant: str = param("center", choices=("center", "mean"))


def test_a_settings_dataclass_declares_its_node_parameters():
    spec = dataclass_params(Window, sigma=1.0)  # a node's own default for one of them
    assert spec["sigma"] == Param(float, 1.0, "blur", unit="px")
    assert spec["size"] == Param(list, [9, 7], "width, height")
    assert spec["variant"].choices == ("center", "mean")
    values = resolve(spec, {"size": [5, 5]})
    assert make_settings(Window, values) == Window(sigma=1.0, size=(5, 5))
    assert make_settings(Window, {}) == Window()
    assert list(dataclass_params(Window, only=("variant",))) == ["variant"]
    with pytest.raises(ParamError, match="Window has no field 'sigmaa'"):
        dataclass_params(Window, sigmaa=1.0)


def test_a_node_shows_its_spec_in_help_and_refuses_a_value_not_allowed():
    r = subprocess.run(
        [PY, "-m", "nodes.report", "--help"], env=env(), capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stderr
    assert "until (str, default 'descent')" in r.stdout
    assert "[one of 'descent', 'tiles', 'dem']" in r.stdout
    r = subprocess.run(
        [PY, "-m", "nodes.report", "-p", "out=/nowhere", "-p", "until=dusk"],
        env=env(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2
    assert r.stderr.strip().endswith(
        "report: parameter 'until' = 'dusk' is not one of 'descent', 'tiles', 'dem'"
    ), r.stderr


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
