"""The RLDS reader's fast paths (raw packed payloads through upb, one-byte varint lists, cached
JPEG headers) answer exactly what protobuf's typed decoding answers, on records from an
independent encoder and on odd encodings (split chunks, unpacked values, truncated values)."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image
from tfrecord import example_pb2

from remix_core.data.sources import rlds
from remix_core.data.sources.rlds import decode_bytes, decode_floats, decode_int64s, parse_example_index

from tests.remix_core.data.sources.tfrecord_util import make_example


def _varint(n: int) -> bytes:
    n &= (1 << 64) - 1
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if not n:
            return bytes(out + bytes([b]))
        out.append(b | 0x80)


def test_bytes_values_of_one_two_and_three_byte_lengths():
    """Frames of 5 B, 200 B (2-byte length) and 20 kB (3-byte length) come back byte for byte."""
    vals = [b"x" * 5, bytes(range(200)), bytes(np.random.default_rng(0).integers(0, 256, 20000, dtype=np.uint8))]
    ex = make_example({"f": vals, "e": np.array([7], np.int64)})
    idx = parse_example_index(ex)
    assert decode_bytes(idx["f"]) == vals
    assert decode_int64s(idx["e"]).tolist() == [7]


def test_packed_lists_match_the_protobuf_values():
    floats = np.linspace(-3, 3, 2000, dtype=np.float32)  # 8000 B: a 2-byte length prefix
    ints = np.array([0, 1, 127, 128, 300, -1, 2**40], np.int64)  # 1- to 10-byte varints, > 16 B packed
    flags = np.array([1, 0, 0, 1], np.int64)  # <= 16 B packed: the small path
    ex = make_example({"f": floats, "i": ints, "b": flags})
    idx = parse_example_index(ex)
    assert decode_floats(idx["f"]).tobytes() == floats.tobytes()
    assert decode_int64s(idx["i"]).tolist() == ints.tolist()
    assert decode_int64s(idx["b"]).tolist() == [1, 0, 0, 1]


def test_non_minimal_varint_tags_parse_like_minimal_ones():
    """A tag written as two varint bytes (0x8A 0x00 = field 1, wire 2) is still that field."""
    def ld(tag: bytes, payload: bytes) -> bytes:
        return tag + _varint(len(payload)) + payload

    long1, long2 = b"\x8a\x00", b"\x92\x00"  # tags 0x0A and 0x12, padded to two bytes
    floats = ld(long1, np.array([1.5, -2.0], "<f4").tobytes())
    entry = ld(long1, b"k") + ld(long2, ld(b"\x12", floats))  # key, value: Feature{float_list}
    ex = ld(long1, ld(long1, entry))
    idx = parse_example_index(ex)
    assert list(idx) == ["k"]
    assert decode_floats(idx["k"]).tolist() == [1.5, -2.0]


def _ld(num: int, payload: bytes) -> bytes:
    return _varint(num << 3 | 2) + _varint(len(payload)) + payload


def _record(key: bytes, feature: bytes) -> bytes:
    """Example{features{feature{key: <feature bytes>}}} written by hand."""
    return _ld(1, _ld(1, _ld(1, key) + _ld(2, feature)))


def test_two_packed_chunks_concatenate():
    """Protobuf allows a repeated field in several chunks; the one-chunk fast path must not drop any."""
    chunk = _ld(1, np.array([1.0], "<f4").tobytes())  # one packed field 1
    rec = _record(b"f", _ld(2, chunk + chunk))
    assert decode_floats(parse_example_index(rec)["f"]).tolist() == [1.0, 1.0]
    assert example_pb2.Example.FromString(rec).features.feature["f"].float_list.value == [1.0, 1.0]


def test_packed_and_unpacked_chunks_in_one_list():
    """A packed chunk followed by unpacked values (wire types 5 and 0) lands partly in the unknown
    fields of the raw schema; the typed re-parse must give every value, in order, like protobuf."""
    floats = _ld(1, np.array([1.0, 2.0], "<f4").tobytes()) + _varint(1 << 3 | 5) + np.array([3.0], "<f4").tobytes()
    ints = _ld(1, _varint(5) + _varint(300)) + _varint(1 << 3 | 0) + _varint(-2)
    for key, feat, want in ((b"f", _ld(2, floats), [1.0, 2.0, 3.0]), (b"i", _ld(3, ints), [5, 300, -2])):
        rec = _record(key, feat)
        f = parse_example_index(rec)[key.decode()]
        got = decode_floats(f) if key == b"f" else decode_int64s(f)
        assert got.tolist() == want
        typed = example_pb2.Example.FromString(rec).features.feature[key.decode()]
        assert list((typed.float_list if key == b"f" else typed.int64_list).value) == want


def _jpeg(rgb: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=90)
    return buf.getvalue()


@pytest.fixture
def empty_header_cache():
    rlds._JPEG_HEADERS.clear()
    rlds._JPEG_HEADER_SIZES.clear()
    yield
    rlds._JPEG_HEADERS.clear()
    rlds._JPEG_HEADER_SIZES.clear()


def test_cached_jpeg_header_gives_the_parsed_answer(empty_header_cache):
    """Frames of one camera share a header: after the first, answers come from the cache and equal a fresh parse."""
    const = _jpeg(np.full((48, 64, 3), 90, np.uint8))
    noise = _jpeg(np.random.default_rng(2).integers(0, 256, (48, 64, 3), dtype=np.uint8))
    fresh = {}
    for name, b in (("const", const), ("noise", noise)):
        rlds._JPEG_HEADERS.clear()
        rlds._JPEG_HEADER_SIZES.clear()
        fresh[name] = rlds._jpeg_has_detail(b)
    assert fresh == {"const": False, "noise": True}
    rlds._JPEG_HEADERS.clear()
    rlds._JPEG_HEADER_SIZES.clear()
    assert rlds._jpeg_has_detail(const) is False  # parses, fills the cache
    assert len(rlds._JPEG_HEADERS) == 1
    header = next(iter(rlds._JPEG_HEADERS))
    assert noise.startswith(header)  # same encoder settings: the same header bytes
    assert rlds._jpeg_has_detail(noise) is True  # from the cache
    assert rlds._all_blank([const, const]) and not rlds._all_blank([noise])


def test_header_cache_stays_bounded(empty_header_cache):
    for w in range(8, 8 + 2 * rlds._JPEG_HEADERS_MAX):
        rlds._jpeg_has_detail(_jpeg(np.full((8, w, 3), 10, np.uint8)))  # each width: its own header
        assert len(rlds._JPEG_HEADERS) <= rlds._JPEG_HEADERS_MAX
        assert sorted(rlds._JPEG_HEADER_SIZES) == sorted({len(h) for h in rlds._JPEG_HEADERS})


def test_int64_list_matches_decode_int64s():
    """Episode-level ints (small packed, large packed, negative) as Python ints, equal to the numpy path."""
    from remix_core.data.sources.rlds import _int64_list

    cases = {"one": np.array([7], np.int64), "neg1": np.array([-1], np.int64), "neg": np.array([-1, -(2**63)], np.int64),
             "big": np.arange(-20, 20, dtype=np.int64) * 2**33}
    ex = make_example(cases)
    idx = parse_example_index(ex)
    for name, want in cases.items():
        got = _int64_list(idx[name])
        assert got == want.tolist() == decode_int64s(idx[name]).tolist()
        assert all(type(v) is int for v in got)


def test_one_byte_int64_lists_and_their_neighbours():
    """Lists whose every value is one varint byte (0..127) take a vectorized path; a 128 (two bytes)
    or an empty list must still decode like the general path and protobuf."""
    from remix_core.data.sources.rlds import _int64_list

    cases = {"flags": np.array([1, 0, 0, 1] * 10, np.int64), "edge": np.array([0, 127], np.int64),
             "two": np.array([127, 128, 5], np.int64), "empty": np.zeros(0, np.int64)}
    ex = make_example(cases)
    idx = parse_example_index(ex)
    for name, want in cases.items():
        assert decode_int64s(idx[name]).dtype == np.int64
        assert decode_int64s(idx[name]).tolist() == want.tolist() == _int64_list(idx[name])


def test_bytes_value_running_past_its_list_is_malformed():
    """A BytesList whose last value's length runs past the list: upb's DecodeError, as _Malformed."""
    good = _ld(1, _ld(1, b"abc") + _ld(1, b"defg"))
    bad = _ld(1, _ld(1, b"abc") + _varint(1 << 3 | 2) + _varint(9) + b"defg")  # says 9, holds 4
    assert decode_bytes(parse_example_index(_record(b"f", good))["f"]) == [b"abc", b"defg"]
    with pytest.raises(rlds._Malformed):
        parse_example_index(_record(b"f", bad))


def test_metadata_fields_decode_on_first_use_and_name_a_bad_one():
    """Episode metadata is decoded when a domain rule first reads it: the same strings as an eager
    decode, sorted by name; a malformed one raises then, naming the shard and the record."""
    ex = make_example({"episode_metadata/z_id": np.array([7, 300], np.int64), "episode_metadata/a_path": [b"x/y.h5"],
                       "episode_metadata/m": np.array([0.5], np.float32), "steps/action": np.zeros(4, np.float32)})
    fields = rlds._MetadataFields(parse_example_index(ex), "shard.tfrecord", 3)
    assert dict(fields) == {"episode_metadata/a_path": "x/y.h5", "episode_metadata/m": "0.5",
                            "episode_metadata/z_id": "7,300"}
    assert list(fields) == sorted(fields) and fields.get("episode_metadata/none") is None and len(fields) == 3
    bad = rlds._MetadataFields(parse_example_index(_record(b"episode_metadata/f", _ld(2, _ld(1, b"abc")))), "s.tfrecord", 5)
    with pytest.raises(rlds.RemixError, match=r"s\.tfrecord.*record 5.*malformed"):
        dict(bad)
