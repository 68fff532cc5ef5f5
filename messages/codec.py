"""The regolab wire format: one msgpack header frame, then one raw frame per numpy array.

Frame 0 is a msgpack map::

    {"rl": 1,                       # wire format version (WIRE_VERSION)
     "type": "depth_map", "v": 1,   # message type and its schema version (messages.types)
     "seq": 17,                     # per-publisher sequence number, from 0
     "mono_ns": 123,                # CLOCK_MONOTONIC at send, ns (one clock for a whole host)
     "sim_time": 4.5 | None,        # simulation time, s
     "source": "stereo.0",          # sending node
     "frame_id": "3/cam1",          # coordinate frame / image id, "" if none
     "fields": {...},               # the scalar fields of the schema
     "arrays": [[name, dtype, shape, order], ...]}   # order "C" or "F"

Frames 1..n are the raw buffers of the arrays in the order of ``"arrays"``. ``encode`` hands
the arrays' own memory to ZeroMQ (no copy) and ``decode`` returns arrays that are views on the
received frames (no copy, read-only).

``decode`` checks everything against ``messages.types.SCHEMAS`` and raises ``DecodeError``
(a ``ValueError``) naming the problem; it raises nothing else, whatever the input.
``encode`` applies the same checks and raises ``EncodeError`` (also a ``ValueError``).
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from .types import SCHEMAS, Schema

WIRE_VERSION = 1
MAX_HEADER_BYTES = 16 << 20
_HEADER_KEYS = frozenset(
    {"rl", "type", "v", "seq", "mono_ns", "sim_time", "source", "frame_id", "fields", "arrays"}
)


class DecodeError(ValueError):
    """A received message is malformed or does not match its schema; the text says how."""


class EncodeError(ValueError):
    """A message to send does not match its schema; the text says how."""


@dataclass(frozen=True, slots=True)
class Header:
    type: str
    version: int
    seq: int
    mono_ns: int
    sim_time: float | None
    source: str
    frame_id: str


class Message:
    """A decoded message: ``.type``, ``.header`` (``Header``), ``.fields`` (dict), ``.arrays``
    (dict of read-only numpy arrays, views on the received frames). Fields and arrays are
    also attributes: ``msg.station``, ``msg.depth``. ``.frames`` keeps the wire frames (for
    recording and replay without re-encoding)."""

    __slots__ = ("type", "header", "fields", "arrays", "frames")

    def __init__(self, header: Header, fields: dict, arrays: dict, frames: list | None = None):
        self.type = header.type
        self.header = header
        self.fields = fields
        self.arrays = arrays
        self.frames = frames

    def __getattr__(self, name: str) -> Any:
        # only called when normal lookup fails, so slots stay fast
        try:
            return self.fields[name]
        except KeyError:
            pass
        try:
            return self.arrays[name]
        except KeyError:
            raise AttributeError(f"{self.type} message has no field or array {name!r}") from None

    def __repr__(self) -> str:
        arrs = ", ".join(f"{k}={v.dtype}{list(v.shape)}" for k, v in self.arrays.items())
        return (
            f"Message({self.type} v{self.header.version} seq={self.header.seq} "
            f"source={self.header.source!r} fields={self.fields!r} arrays=[{arrs}])"
        )

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in self.arrays.values())


# --- field checks shared by encode and decode ---------------------------------------------


def _type_ok(value: Any, expected: type | tuple[type, ...]) -> bool:
    kinds = expected if isinstance(expected, tuple) else (expected,)
    for kind in kinds:
        if kind is bool:
            if isinstance(value, bool):
                return True
        elif kind is int:
            if isinstance(value, int) and not isinstance(value, bool):
                return True
        elif kind is float:
            # ints are valid floats (msgpack keeps 1.0 as float, but senders write 0 for 0.0)
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                return True
        elif kind is list:
            if isinstance(value, list):
                return True
        elif isinstance(value, kind):
            return True
    return False


def _type_name(expected: type | tuple[type, ...]) -> str:
    kinds = expected if isinstance(expected, tuple) else (expected,)
    return " or ".join(k.__name__ for k in kinds)


def _check_fields(mtype: str, schema: Schema, fields: Mapping, err: type[ValueError]) -> None:
    for name, expected in schema.fields.items():
        if name not in fields or fields[name] is None:
            if name in schema.optional:
                continue
            raise err(f"{mtype}: missing field {name!r}")
        value = fields[name]
        if not _type_ok(value, expected):
            raise err(
                f"{mtype}: field {name!r} must be {_type_name(expected)}, "
                f"got {type(value).__name__}"
            )
    extra = [k for k in fields if k not in schema.fields]
    if extra:
        raise err(f"{mtype}: unknown field(s) {sorted(map(str, extra))}")


def _allowed_dtypes(spec: str | tuple[str, ...]) -> tuple[str, ...]:
    return spec if isinstance(spec, tuple) else (spec,)


def _schema_for(mtype: Any, version: Any, err: type[ValueError]) -> Schema:
    if not isinstance(mtype, str):
        raise err(f"message type must be a string, got {type(mtype).__name__}")
    schema = SCHEMAS.get(mtype)
    if schema is None:
        raise err(f"unknown message type {mtype!r}")
    if version is not None and version != schema.version:
        raise err(
            f"{mtype}: schema version {version!r}, this build speaks version {schema.version}"
        )
    return schema


def _plain(value: Any) -> Any:
    """numpy scalars and small arrays in fields -> python values (msgpack cannot pack them)."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    if isinstance(value, list):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


# --- encode ---------------------------------------------------------------------------------


def encode(
    mtype: str,
    fields: Mapping | None = None,
    arrays: Mapping | None = None,
    *,
    seq: int = 0,
    mono_ns: int | None = None,
    sim_time: float | None = None,
    source: str = "",
    frame_id: str = "",
) -> list:
    """Encode one message into ZeroMQ frames.

    Parameters: ``mtype`` a key of ``SCHEMAS``; ``fields`` its scalar fields (numpy scalars
    accepted); ``arrays`` name -> numpy array of the schema's dtype and ndim (any memory
    order; non-contiguous arrays are copied once, C- or F-contiguous ones are not).
    Returns ``[header: bytes, buffer, ...]`` ready for ``socket.send_multipart(copy=False)``.
    The array buffers are referenced, not copied: do not write into them after sending.
    Raises ``EncodeError`` naming the first mismatch with the schema.
    """
    schema = _schema_for(mtype, None, EncodeError)
    fields = {k: _plain(v) for k, v in (fields or {}).items()}
    _check_fields(mtype, schema, fields, EncodeError)
    fields = {k: v for k, v in fields.items() if v is not None}
    arrays = dict(arrays or {})
    descr, bufs = [], []
    for name, spec in schema.arrays.items():
        arr = arrays.pop(name, None)
        if arr is None:
            if name in schema.optional:
                continue
            raise EncodeError(f"{mtype}: missing array {name!r}")
        if not isinstance(arr, np.ndarray):
            arr = np.asarray(arr)
        dtypes, ndim = _allowed_dtypes(spec[0]), spec[1]
        if arr.dtype.name not in dtypes:
            raise EncodeError(
                f"{mtype}: array {name!r} must be {' or '.join(dtypes)}, got {arr.dtype.name}"
            )
        if arr.ndim != ndim:
            raise EncodeError(
                f"{mtype}: array {name!r} must have {ndim} dimensions, got shape {arr.shape}"
            )
        if not arr.dtype.isnative:
            arr = arr.astype(arr.dtype.newbyteorder("="))
        if arr.flags.c_contiguous:
            order = "C"
        elif arr.flags.f_contiguous:
            order = "F"
        else:
            arr, order = np.ascontiguousarray(arr), "C"
        descr.append([name, arr.dtype.name, list(arr.shape), order])
        # a flat byte view of the array's own memory, in memory order
        bufs.append(memoryview(arr.reshape(-1, order=order).view(np.uint8)))
    if arrays:
        raise EncodeError(f"{mtype}: unknown array(s) {sorted(arrays)}")
    if sim_time is not None:
        sim_time = float(sim_time)
    header = {
        "rl": WIRE_VERSION,
        "type": mtype,
        "v": schema.version,
        "seq": int(seq),
        "mono_ns": time.monotonic_ns() if mono_ns is None else int(mono_ns),
        "sim_time": sim_time,
        "source": str(source),
        "frame_id": str(frame_id),
        "fields": fields,
        "arrays": descr,
    }
    try:
        packed = msgpack.packb(header, use_bin_type=True)
    except (TypeError, ValueError, OverflowError) as e:
        raise EncodeError(f"{mtype}: cannot pack fields: {e}") from None
    return [packed, *bufs]


# --- decode ---------------------------------------------------------------------------------


def frame_view(frame: Any) -> memoryview:
    """A flat byte view of one frame (``zmq.Frame``, bytes, memoryview or numpy array), no copy.
    Raises DecodeError if it is not a byte buffer."""
    buf = getattr(frame, "buffer", None)  # zmq.Frame: its memory, no copy
    if buf is None:
        buf = frame
    try:
        return memoryview(buf).cast("B")
    except (TypeError, ValueError) as e:
        raise DecodeError(f"frame is not a byte buffer ({type(frame).__name__}): {e}") from None


def _unpack_header(frame: Any) -> dict:
    raw = frame_view(frame)
    if len(raw) > MAX_HEADER_BYTES:
        raise DecodeError(f"header frame of {len(raw)} bytes exceeds {MAX_HEADER_BYTES}")
    try:
        header = msgpack.unpackb(raw, raw=False, strict_map_key=True, use_list=True)
    except Exception as e:  # msgpack raises many kinds (ExtraData, FormatError, StackError, ...)
        raise DecodeError(f"header is not valid msgpack: {type(e).__name__}: {e}") from None
    if not isinstance(header, dict):
        raise DecodeError(f"header must be a msgpack map, got {type(header).__name__}")
    return header


def decode(frames: Iterable, *, keep_frames: bool = False) -> Message:
    """Decode ZeroMQ frames (``zmq.Frame``, bytes or buffers) into a ``Message``.

    Arrays are read-only views on the frames (no copy). Checks, each raising ``DecodeError``
    naming the problem: header not msgpack or not a map, wire version, unknown header key,
    unknown type, wrong schema version, header field types, missing/extra/ill-typed field,
    missing/extra array, wrong dtype/ndim/shape/order, truncated or surplus frames.
    """
    try:
        frames = list(frames)
    except Exception as e:
        raise DecodeError(f"frames are not iterable: {e}") from None
    if not frames:
        raise DecodeError("no frames")
    h = _unpack_header(frames[0])
    if h.get("rl") != WIRE_VERSION:
        raise DecodeError(f"wire format version {h.get('rl')!r}, expected {WIRE_VERSION}")
    unknown = [k for k in h if k not in _HEADER_KEYS]
    if unknown:
        raise DecodeError(f"unknown header key(s) {sorted(map(str, unknown))}")
    mtype = h.get("type")
    schema = _schema_for(mtype, h.get("v"), DecodeError)
    assert isinstance(mtype, str)  # _schema_for refused any other type
    for key, kind in (
        ("v", int),
        ("seq", int),
        ("mono_ns", int),
        ("source", str),
        ("frame_id", str),
        ("fields", dict),
        ("arrays", list),
    ):
        if key not in h:
            raise DecodeError(f"{mtype}: header lacks {key!r}")
        if not _type_ok(h[key], kind):
            raise DecodeError(
                f"{mtype}: header {key!r} must be {kind.__name__}, got {type(h[key]).__name__}"
            )
    sim_time = h.get("sim_time")
    if sim_time is not None and not _type_ok(sim_time, float):
        raise DecodeError(f"{mtype}: header 'sim_time' must be a number or nil")
    fields = h["fields"]
    _check_fields(mtype, schema, fields, DecodeError)
    descr = h["arrays"]
    if len(frames) != 1 + len(descr):
        what = "truncated" if len(frames) < 1 + len(descr) else "surplus frames"
        raise DecodeError(
            f"{mtype}: {what}: header describes {len(descr)} array(s), "
            f"got {len(frames) - 1} array frame(s)"
        )
    arrays = {}
    for i, d in enumerate(descr):
        if not (isinstance(d, list) and len(d) == 4):
            raise DecodeError(f"{mtype}: array descriptor {i} must be [name, dtype, shape, order]")
        name, dtype, shape, order = d
        if not isinstance(name, str) or name not in schema.arrays:
            raise DecodeError(f"{mtype}: unknown array {name!r}")
        if name in arrays:
            raise DecodeError(f"{mtype}: array {name!r} appears twice")
        dtypes, ndim = _allowed_dtypes(schema.arrays[name][0]), schema.arrays[name][1]
        if dtype not in dtypes:
            raise DecodeError(
                f"{mtype}: array {name!r} must be {' or '.join(dtypes)}, got {dtype!r}"
            )
        if (
            not isinstance(shape, list)
            or len(shape) != ndim
            or not all(_type_ok(s, int) and 0 <= s < 2**40 for s in shape)
        ):
            raise DecodeError(f"{mtype}: array {name!r} shape {shape!r} is not {ndim} sizes >= 0")
        if order not in ("C", "F"):
            raise DecodeError(f"{mtype}: array {name!r} order {order!r} is not 'C' or 'F'")
        dt = np.dtype(dtype)
        count = 1
        for s in shape:
            count *= s
        buf = frame_view(frames[1 + i])
        if len(buf) != count * dt.itemsize:
            raise DecodeError(
                f"{mtype}: array {name!r} {dtype}{shape} needs {count * dt.itemsize} "
                f"bytes, frame has {len(buf)}"
            )
        arr = np.frombuffer(buf, dtype=dt, count=count).reshape(shape, order=order)
        arr.flags.writeable = False
        arrays[name] = arr
    missing = [n for n in schema.arrays if n not in arrays and n not in schema.optional]
    if missing:
        raise DecodeError(f"{mtype}: missing array(s) {missing}")
    header = Header(
        mtype,
        h["v"],
        h["seq"],
        h["mono_ns"],
        None if sim_time is None else float(sim_time),
        h["source"],
        h["frame_id"],
    )
    return Message(header, dict(fields), arrays, frames if keep_frames else None)


def peek_header(frame: Any) -> dict:
    """The header frame's keys, unchecked (``{}`` if it cannot be read; never raises)."""
    try:
        return _unpack_header(frame)
    except DecodeError:
        return {}


def peek_type(frame: Any) -> str | None:
    """The type named in a header frame, or None if it cannot be read (never raises)."""
    t = peek_header(frame).get("type")
    return t if isinstance(t, str) else None


# --- one buffer for a whole message (latest-only topics, records) ---------------------------

PACK_MAGIC = b"RLPK"
_ALIGN = 16


def _pad(n: int) -> int:
    return -n % _ALIGN


def pack_frames(frames: Iterable) -> bytes:
    """The frames of a message as one buffer: ``b"RLPK"``, u32 count, u64 length per frame,
    then each frame, every part starting on a 16-byte boundary (so arrays stay aligned).
    Used where a transport keeps whole messages only (ZeroMQ's CONFLATE) and by records."""
    bufs = [frame_view(f) for f in frames]
    head = (
        PACK_MAGIC
        + np.array([len(bufs)], "<u4").tobytes()
        + np.array([len(b) for b in bufs], "<u8").tobytes()
    )
    parts: list[bytes | memoryview] = [head, bytes(_pad(len(head)))]
    for b in bufs:
        parts += [b, bytes(_pad(len(b)))]
    return b"".join(parts)


def unpack_frames(data: Any) -> list[memoryview]:
    """The frames packed by ``pack_frames``, as views on ``data`` (no copy). Raises DecodeError."""
    view = frame_view(data)
    if len(view) < 8 or view[:4] != PACK_MAGIC:
        raise DecodeError("not a packed message (magic)")
    n = int(np.frombuffer(view, "<u4", 1, 4)[0])
    if 8 + 8 * n > len(view):
        raise DecodeError(
            f"packed message truncated: {n} frame lengths do not fit in {len(view)} bytes"
        )
    lens = np.frombuffer(view, "<u8", n, 8)
    pos = 8 + 8 * n
    pos += _pad(pos)
    out = []
    for ln in lens.tolist():
        if pos + ln > len(view):
            raise DecodeError(
                f"packed message truncated: frame of {ln} bytes at {pos}, buffer {len(view)}"
            )
        out.append(view[pos : pos + ln])
        pos += ln + _pad(ln)
    if pos != len(view):
        raise DecodeError(f"packed message has {len(view) - pos} surplus bytes")
    return out
