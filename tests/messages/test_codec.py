import msgpack
import numpy as np
import pytest
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from messages import SCHEMAS, DecodeError, EncodeError, Message, decode, encode


def depth_map(h=4, w=5):
    rng = np.random.default_rng(0)
    depth = rng.random((h, w), dtype=np.float32)
    return dict(
        fields={
            "pair_id": "p1",
            "pass_id": "preview",
            "frame_id": "3/cam1",
            "camera": "cam1",
            "min_disparity": 0,
            "n_disparities": 128,
            "valid_fraction": 0.9,
            "compute_s": 1.5,
        },
        arrays={
            "depth": depth,
            "valid": depth > 0.2,
            "R": np.eye(3),
            "C": np.array([1.0, 2, 3]),
            "K": np.eye(3) * 2,
            "dist": np.zeros(5),
        },
    )


def test_roundtrip_values_and_header():
    m = depth_map()
    frames = encode(
        "depth_map",
        m["fields"],
        m["arrays"],
        seq=7,
        sim_time=2.5,
        source="stereo.0",
        frame_id="3/cam1",
    )
    msg = decode(frames)
    assert isinstance(msg, Message)
    assert msg.type == "depth_map" and msg.header.seq == 7 and msg.header.sim_time == 2.5
    assert msg.header.source == "stereo.0" and msg.header.frame_id == "3/cam1"
    assert msg.header.version == SCHEMAS["depth_map"].version
    assert msg.n_disparities == 128 and msg.fields["pair_id"] == "p1"
    for k, v in m["arrays"].items():
        np.testing.assert_array_equal(msg.arrays[k], v)
        assert msg.arrays[k].dtype == v.dtype
    np.testing.assert_array_equal(msg.depth, m["arrays"]["depth"])
    with pytest.raises(AttributeError, match="nope"):
        _ = msg.nope


def test_fortran_and_strided_arrays_keep_values():
    m = depth_map(6, 8)
    m["arrays"]["depth"] = np.asfortranarray(m["arrays"]["depth"])
    m["arrays"]["valid"] = np.ones((12, 16), bool)[::2, ::2]  # strided view
    msg = decode(encode("depth_map", m["fields"], m["arrays"]))
    np.testing.assert_array_equal(msg.depth, m["arrays"]["depth"])
    assert msg.depth.flags.f_contiguous
    assert msg.valid.shape == (6, 8) and msg.valid.all()


def test_optional_array_may_be_absent():
    f = {
        "frame_id": "0/cam0",
        "station": 0,
        "camera": "cam0",
        "exposure_us": 100,
        "gain": 1.0,
        "x_axis": 0.5,
        "stamp_ns": 1,
    }
    a = {"gray": np.zeros((3, 4), np.uint8), "R": np.eye(3), "C": np.zeros(3)}
    msg = decode(encode("camera_frame", f, a))
    assert "bayer" not in msg.arrays
    a["bayer"] = np.zeros((6, 8), np.uint16)
    assert decode(encode("camera_frame", f, a)).bayer.dtype == np.uint16


def test_zero_copy_over_zmq():
    ctx = zmq.Context.instance()
    a, b = ctx.socket(zmq.PAIR), ctx.socket(zmq.PAIR)
    a.bind("inproc://codec-test")
    b.connect("inproc://codec-test")
    m = depth_map(512, 512)
    a.send_multipart(encode("depth_map", m["fields"], m["arrays"]), copy=False)
    frames = b.recv_multipart(copy=False)
    msg = decode(frames)
    buf = np.frombuffer(frames[1].buffer, np.uint8)
    assert np.shares_memory(msg.depth, buf)  # a view on the frame, not a copy
    assert not msg.depth.flags.writeable
    np.testing.assert_array_equal(msg.depth, m["arrays"]["depth"])
    a.close()
    b.close()


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda h, f: h.update(type="no_such"), "unknown message type 'no_such'"),
        (lambda h, f: h.update(v=99), "schema version 99"),
        (lambda h, f: h.update(rl=2), "wire format version"),
        (lambda h, f: h["fields"].pop("pair_id"), "missing field 'pair_id'"),
        (lambda h, f: h["fields"].update(bogus=1), r"unknown field\(s\) \['bogus'\]"),
        (lambda h, f: h["fields"].update(n_disparities="x"), "'n_disparities' must be int"),
        (lambda h, f: h["arrays"][0].__setitem__(1, "float64"), "array 'depth' must be float32"),
        (lambda h, f: h["arrays"][0].__setitem__(2, [4]), "shape"),
        (lambda h, f: h["arrays"][0].__setitem__(2, [4, 6]), "needs 96 bytes, frame has 80"),
        (lambda h, f: f.pop(), "truncated"),
        (lambda h, f: f.append(b"x"), "surplus frames"),
        (lambda h, f: h.update(extra=1), "unknown header key"),
        (lambda h, f: h.update(seq="a"), "'seq' must be int"),
    ],
)
def test_decode_names_the_problem(mutate, match):
    m = depth_map()
    frames = encode("depth_map", m["fields"], m["arrays"])
    h = msgpack.unpackb(frames[0])
    frames = [bytes(f) for f in frames[1:]]
    mutate(h, frames)
    with pytest.raises(DecodeError, match=match):
        decode([msgpack.packb(h), *frames])


def test_decode_rejects_garbage_header():
    with pytest.raises(DecodeError, match="not valid msgpack"):
        decode([b"\xc1"])
    with pytest.raises(DecodeError, match="no frames"):
        decode([])
    with pytest.raises(DecodeError, match="must be a msgpack map"):
        decode([msgpack.packb([1, 2])])


def test_encode_checks_schema():
    m = depth_map()
    with pytest.raises(EncodeError, match="unknown message type"):
        encode("nope", {})
    with pytest.raises(EncodeError, match="missing array 'valid'"):
        encode("depth_map", m["fields"], {k: v for k, v in m["arrays"].items() if k != "valid"})
    with pytest.raises(EncodeError, match="must be float32, got float64"):
        encode("depth_map", m["fields"], {**m["arrays"], "depth": np.zeros((2, 2))})
    with pytest.raises(EncodeError, match="unknown array"):
        encode("depth_map", m["fields"], {**m["arrays"], "extra": np.zeros(2)})
    with pytest.raises(EncodeError, match="must be bool"):
        encode(
            "dem_update",
            {
                "pass_id": "a",
                "n_fused": 1,
                "n_expected": 1,
                "x0": 0,
                "y0": 0,
                "resolution": 0.003,
                "path": "",
                "final": 1,
            },
        )


def test_numpy_scalars_in_fields_are_accepted():
    f = {"pass_id": "a", "n_items": np.int64(3), "what": "depth"}
    assert decode(encode("pass_complete", f)).n_items == 3


# --- fuzzing: the decoder raises DecodeError and nothing else ----------------------------

_valid = encode("depth_map", **depth_map())
_valid_bytes = [bytes(f) for f in _valid]
_msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=8)
    | st.binary(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=12,
)


def _decode_or_decodeerror(frames):
    try:
        decode(frames)
    except DecodeError:
        pass


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.binary(max_size=64), max_size=5))
def test_fuzz_random_frames(frames):
    _decode_or_decodeerror(frames)


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_fuzz_mutated_valid_header(data):
    h = msgpack.unpackb(_valid_bytes[0])
    where = data.draw(st.sampled_from(["top", "fields", "arrays", "descr"]))
    value = data.draw(_msgpack_values)
    if where == "top":
        h[data.draw(st.sampled_from(sorted(h) + ["zz"]))] = value
    elif where == "fields":
        h["fields"][data.draw(st.sampled_from(sorted(h["fields"]) + ["zz"]))] = value
    elif where == "arrays":
        h["arrays"] = value
    else:
        d = h["arrays"][data.draw(st.integers(0, len(h["arrays"]) - 1))]
        d[data.draw(st.integers(0, 3))] = value
    frames = [msgpack.packb(h, use_bin_type=True), *_valid_bytes[1:]]
    frames = data.draw(st.sampled_from([frames, frames[:-1], frames + [b""]]))
    _decode_or_decodeerror(frames)


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=1, max_size=len(_valid_bytes[0])), st.integers(0, 10))
def test_fuzz_corrupted_header_bytes(noise, start):
    raw = bytearray(_valid_bytes[0])
    raw[start : start + len(noise)] = noise
    _decode_or_decodeerror([bytes(raw), *_valid_bytes[1:]])


def test_fuzz_any_object_as_frame():
    for junk in ([object()], [1, 2], "abc", None, [None], [b"\x80", 3.0]):
        _decode_or_decodeerror(junk)


def test_pack_roundtrip_keeps_alignment_and_values():
    from messages import pack_frames, unpack_frames

    frames = encode("depth_map", **depth_map(7, 9))
    packed = pack_frames(frames)
    out = unpack_frames(packed)
    assert [bytes(a) for a in out] == [bytes(memoryview(f).cast("B")) for f in frames]
    base = np.frombuffer(packed, np.uint8).ctypes.data
    assert all((np.frombuffer(f, np.uint8).ctypes.data - base) % 16 == 0 for f in out if len(f))
    msg = decode(out)
    np.testing.assert_array_equal(msg.depth, depth_map(7, 9)["arrays"]["depth"])


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200), st.integers(0, 199))
def test_fuzz_unpack_frames(noise, cut):
    from messages import pack_frames, unpack_frames

    packed = bytearray(pack_frames(_valid_bytes))
    data = bytes(packed[:cut]) + noise
    for blob in (data, bytes(packed[:4]) + noise, bytes(packed[: len(packed) - cut])):
        try:
            _decode_or_decodeerror(unpack_frames(blob))
        except DecodeError:
            pass
