"""Typed node parameters: ``PARAMS = {name: (type, default)}``, default None = required.

Types: ``str``, ``int``, ``float`` (an int is accepted), ``bool``, ``list``, ``dict``.
Values come typed from a launch file (TOML) or as text from the command line
(``--param k=v``: ints and floats as Python literals, bools as true/false/yes/no/on/off/1/0,
lists and dicts as JSON).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

SUPPORTED = (str, int, float, bool, list, dict)
_TRUE = {"true", "yes", "on", "1"}
_FALSE = {"false", "no", "off", "0"}


class ParamError(ValueError):
    """A parameter is unknown, missing or of the wrong type; the text names it."""


def check_spec(params: Mapping, where: str = "PARAMS") -> None:
    if not isinstance(params, Mapping):
        raise ParamError(f"{where} must be a dict name -> (type, default)")
    for name, spec in params.items():
        if not (isinstance(spec, tuple) and len(spec) == 2 and spec[0] in SUPPORTED):
            raise ParamError(
                f"{where}[{name!r}] must be (type, default) with type one of "
                f"{', '.join(t.__name__ for t in SUPPORTED)}"
            )


def coerce(name: str, kind: type, value: Any) -> Any:
    """A typed value (from TOML/JSON) checked against ``kind``."""
    ok = {
        bool: lambda v: isinstance(v, bool),
        int: lambda v: isinstance(v, int) and not isinstance(v, bool),
        float: lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
        str: lambda v: isinstance(v, str),
        list: lambda v: isinstance(v, (list, tuple)),
        dict: lambda v: isinstance(v, dict),
    }[kind](value)
    if not ok:
        raise ParamError(
            f"parameter {name!r} must be {kind.__name__}, got {type(value).__name__} {value!r}"
        )
    if kind is float:
        return float(value)
    if kind is list:
        return list(value)
    return value


def parse_text(name: str, kind: type, text: str) -> Any:
    """A value given as text on the command line, converted to ``kind``."""
    try:
        if kind is str:
            return text
        if kind is bool:
            t = text.strip().lower()
            if t in _TRUE:
                return True
            if t in _FALSE:
                return False
            raise ValueError("not a bool")
        if kind is int:
            return int(text, 0)
        if kind is float:
            return float(text)
        value = json.loads(text)
        return coerce(name, kind, value)
    except (ValueError, json.JSONDecodeError) as e:
        raise ParamError(
            f"parameter {name!r}: cannot read {text!r} as {kind.__name__} ({e})"
        ) from None


def resolve(
    spec: Mapping, typed: Mapping | None = None, text: Mapping | None = None, where: str = ""
) -> dict:
    """The full parameter dict: defaults, then ``typed`` values, then ``text`` overrides.
    Raises ``ParamError`` for an unknown name, a wrong type or a missing required value."""
    check_spec(spec)
    pre = f"{where}: " if where else ""
    out = {name: default for name, (_, default) in spec.items()}
    for source, conv in ((typed or {}, coerce), (text or {}, parse_text)):
        for name, value in source.items():
            if name not in spec:
                raise ParamError(
                    f"{pre}unknown parameter {name!r} (known: {', '.join(sorted(spec)) or 'none'})"
                )
            try:
                out[name] = conv(name, spec[name][0], value)
            except ParamError as e:
                raise ParamError(f"{pre}{e}") from None
    missing = [n for n, v in out.items() if v is None]
    if missing:
        raise ParamError(f"{pre}required parameter(s) not set: {', '.join(missing)}")
    return out
