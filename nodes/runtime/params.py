"""Typed node parameters, declared once: ``PARAMS = {name: Param(type, default, help, ...)}``.

A node declares each parameter with ``Param`` (type, default, help, unit, choices; default
None = required), or, for a library's settings, as fields of a dataclass with ``param(...)``
(``dataclass_params`` turns them into ``Param`` entries, ``make_settings`` builds the
dataclass from a node's resolved values). From that one declaration come the node's
``--help``, the checks of ``resolve`` (at the node's start and in ``regolab launch --check``)
and the settings object. The older form ``(type, default)`` is still read.

Types: ``str``, ``int``, ``float`` (an int is accepted), ``bool``, ``list``, ``dict``.
Values come typed from a launch file (TOML) or as text from the command line
(``--param k=v``: ints and floats as Python literals, bools as true/false/yes/no/on/off/1/0,
lists and dicts as JSON). ``choices`` are the allowed values (of each element, for a list).
"""

from __future__ import annotations

import dataclasses
import json
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

SUPPORTED = (str, int, float, bool, list, dict)
_TRUE = {"true", "yes", "on", "1"}
_FALSE = {"false", "no", "off", "0"}
_ANNOTATION_KINDS: dict[Any, type] = {tuple: list}  # a tuple field is a list parameter
T = typing.TypeVar("T")


class ParamError(ValueError):
    """A parameter is unknown, missing or of the wrong type; the text names it (and ``param``
    is its name, when one parameter is at fault)."""

    def __init__(self, text: str, param: str | None = None):
        super().__init__(text)
        self.param = param


@dataclass(frozen=True)
class Param:
    """One node parameter. ``default`` None: required; ``unit`` e.g. "m", "s", "px";
    ``choices``: the allowed values (each element's, for a list parameter)."""

    kind: type
    default: Any = None
    help: str = ""
    unit: str = ""
    choices: Sequence[Any] = ()  # kept as a tuple

    def __post_init__(self) -> None:
        if self.kind not in SUPPORTED:
            raise ParamError(
                f"Param type must be one of {', '.join(t.__name__ for t in SUPPORTED)}, "
                f"got {self.kind!r}"
            )
        object.__setattr__(self, "choices", tuple(self.choices))
        check_choice("default", self, self.default)

    def describe(self) -> str:
        """One line for ``--help``: type, unit, default, help, choices."""
        head = ", ".join(
            [self.kind.__name__]
            + ([self.unit] if self.unit else [])
            + ["required" if self.default is None else f"default {self.default!r}"]
        )
        text = f"({head})"
        if self.help:
            text += f" {self.help}"
        if self.choices:
            text += f" [one of {_listing(self.choices)}]"
        return text


def _listing(values) -> str:
    return ", ".join(repr(v) if isinstance(v, str) else str(v) for v in values)


def param(default: Any, help: str = "", *, unit: str = "", choices: Sequence[Any] = ()) -> Any:
    """A field of a settings dataclass with what its node parameter needs (see
    ``dataclass_params``): ``x: float = param(0.6, "blur before Census", unit="px")``."""
    meta = {"help": help, "unit": unit, "choices": tuple(choices)}
    if isinstance(default, (list, dict)):
        return dataclasses.field(default_factory=lambda: type(default)(default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def dataclass_params(
    cls: type, only: tuple[str, ...] | None = None, **node_defaults: Any
) -> dict[str, Param]:
    """The node parameters of a settings dataclass's fields (those in ``only``, else all init
    fields), typed by their annotations; ``node_defaults`` replace the dataclass's own for
    this node (a node tuned apart from the library's defaults)."""
    hints = typing.get_type_hints(cls)
    out: dict[str, Param] = {}
    fields = [f for f in dataclasses.fields(cls) if f.init]
    names = [f.name for f in fields]
    for name in list(only or ()) + list(node_defaults):
        if name not in names:
            raise ParamError(f"{cls.__name__} has no field {name!r}")
    for f in fields:
        if only is not None and f.name not in only:
            continue
        kind = typing.get_origin(hints[f.name]) or hints[f.name]
        if f.name in node_defaults:
            default = node_defaults[f.name]
        elif f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = None
        try:
            out[f.name] = Param(
                _ANNOTATION_KINDS.get(kind, kind),
                list(default) if isinstance(default, tuple) else default,
                help=f.metadata.get("help", ""),
                unit=f.metadata.get("unit", ""),
                choices=f.metadata.get("choices", ()),
            )
        except ParamError as e:
            raise ParamError(f"{cls.__name__}.{f.name}: {e}") from None
    return out


def make_settings(cls: type[T], values: Mapping[str, Any]) -> T:
    """The settings dataclass ``cls`` from a node's resolved parameters (its fields that are
    among them; the others keep their defaults)."""
    hints = typing.get_type_hints(cls)
    kw = {}
    for f in dataclasses.fields(typing.cast(Any, cls)):  # a dataclass, as documented
        if f.init and f.name in values:
            v = values[f.name]
            origin = typing.get_origin(hints[f.name]) or hints[f.name]
            kw[f.name] = tuple(v) if origin is tuple else v
    return cls(**kw)


def as_spec(params: Mapping, where: str = "PARAMS") -> dict[str, Param]:
    """``params`` with every entry a ``Param`` (the older ``(type, default)`` tuples read)."""
    if not isinstance(params, Mapping):
        raise ParamError(f"{where} must be a dict name -> Param(type, default, ...)")
    out = {}
    for name, p in params.items():
        if isinstance(p, Param):
            out[name] = p
        elif isinstance(p, tuple) and len(p) == 2 and p[0] in SUPPORTED:
            out[name] = Param(p[0], p[1])
        else:
            raise ParamError(
                f"{where}[{name!r}] must be Param(type, default, ...) or (type, default) with "
                f"type one of {', '.join(t.__name__ for t in SUPPORTED)}"
            )
    return out


def check_spec(params: Mapping, where: str = "PARAMS") -> None:
    as_spec(params, where)


def defaults(params: Mapping) -> dict[str, Any]:
    """Each parameter's default (None for a required one)."""
    return {name: p.default for name, p in as_spec(params).items()}


def help_lines(params: Mapping) -> list[str]:
    """The parameters as ``--help`` lists them, one line each."""
    return [f"  {name} {p.describe()}" for name, p in as_spec(params).items()]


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


def check_choice(name: str, p: Param, value: Any) -> None:
    """Raises ``ParamError`` naming the parameter, the value and the allowed ones when
    ``value`` (a typed value) is not among ``p.choices``."""
    if not p.choices or value is None:
        return
    bad = [v for v in (value if p.kind is list else [value]) if v not in p.choices]
    if bad:
        what = f"has {_listing(bad)}, not" if p.kind is list else f"= {value!r} is not"
        raise ParamError(f"parameter {name!r} {what} one of {_listing(p.choices)}")


def resolve(
    spec: Mapping, typed: Mapping | None = None, text: Mapping | None = None, where: str = ""
) -> dict:
    """The full parameter dict: defaults, then ``typed`` values, then ``text`` overrides.
    Raises ``ParamError`` for an unknown name, a wrong type, a value not among the choices
    or a missing required value."""
    full = as_spec(spec)
    pre = f"{where}: " if where else ""
    out = {name: p.default for name, p in full.items()}
    for source, conv in ((typed or {}, coerce), (text or {}, parse_text)):
        for name, value in source.items():
            if name not in full:
                raise ParamError(
                    f"{pre}unknown parameter {name!r} (known: {', '.join(sorted(full)) or 'none'})"
                )
            try:
                out[name] = conv(name, full[name].kind, value)
                check_choice(name, full[name], out[name])
            except ParamError as e:
                raise ParamError(f"{pre}{e}", name) from None
    missing = [n for n, v in out.items() if v is None]
    if missing:
        raise ParamError(f"{pre}required parameter(s) not set: {', '.join(missing)}")
    return out
