"""RLDS / TFDS source reader: TFRecord shards of tf.train.Example, read without TensorFlow.

A TFDS version directory (`<name>/<version>/`) holds `features.json` (the feature tree: shapes and
dtypes), `dataset_info.json` (splits and shard counts) and the TFRecord shards. RLDS flattens each
episode into one Example whose per-step features are concatenated over time: `steps/action` holds
T*A floats, `steps/observation/<camera>` T encoded JPEGs, and so on.

Why upb: the records are parsed by the protobuf runtime's C backend (upb) against the schema in
proto/tf_example.proto, which declares a numeric list's payload as raw bytes: a float list becomes
one `np.frombuffer`, an int64 list one vectorized varint decode, and nothing is decoded per value in
Python (an unpacked list, legal but rare, is re-parsed with the typed schema). Only the requested
features are decoded (a Bridge episode carries a 5120-float language embedding nobody asked for).
Records are read one at a time (into one reused buffer; local files through the builtin file object,
others through fsspec), so the reader holds one episode, and every record's CRC32C is verified so a
truncated or corrupt shard fails loudly, never silently short. What every writer emits (a float list
in one packed chunk, one-byte flags) takes a one-call fast path; anything else the general decoders.
"""

from __future__ import annotations

import io
import json
import re
import struct
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any, BinaryIO, NamedTuple

import crc32c
import numpy as np
from google.protobuf.message import DecodeError as _DecodeError

from remix_core.runtime import io as rio
from remix_core.runtime.config import SourceConfig
from remix_core.runtime.errors import RemixError
from remix_core.runtime.schema import TRAIN, VAL
from remix_core.data.sources.base import Episode, Shard
from remix_core.data.sources.proto import tf_example_pb2 as _pb

FEATURES_FILE = "features.json"
INFO_FILE = "dataset_info.json"
DEFAULT_TEMPLATE = "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}"
# TFDS split names -> the steps table's splits; other splits (e.g. "test") are not ingested.
SPLIT_NAMES = {"train": TRAIN, "val": VAL, "validation": VAL}
BLANK_TOLERANCE = 2  # max - min per channel (uint8) for a frame to count as one constant colour

_MASK_DELTA = 0xA282EAD8
_CORRUPT_FIX = "re-download or remove the shard"


# ----------------------------------------------------------------------------- TFRecord framing


def masked_crc32c(data: bytes | memoryview) -> int:
    """TFRecord's masked CRC32C (rotate right 15, add a constant) so CRCs of CRCs stay well-mixed."""
    crc = crc32c.crc32c(data)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def iter_records(f: BinaryIO, uri: str, verify: bool = True, reuse: bool = False) -> Iterator[bytes | memoryview]:
    """Records of one TFRecord stream, one at a time: u64 length, masked crc of the length, data, masked crc.

    reuse: read every record into one buffer and yield a memoryview of it, valid until the next
    record (no fresh ~100 kB allocation a record: a quarter of the read's CPU); for a consumer that
    is done with a record when it asks for the next, as the reader is (upb copies what it parses)."""
    i = 0
    buf = bytearray()
    while True:
        head = f.read(12)
        if not head:
            return
        if len(head) < 12:
            raise RemixError(uri, f"record {i}", "truncated record", _CORRUPT_FIX)
        length, len_crc = struct.unpack("<QI", head)
        if verify and masked_crc32c(head[:8]) != len_crc:
            raise RemixError(uri, f"record {i}", "bad CRC", _CORRUPT_FIX)
        if reuse:
            if len(buf) < length + 4:
                buf = bytearray(length + 4 + (length >> 2))  # a little headroom for the next, larger record
            view = memoryview(buf)[:length + 4]
            got = 0
            while got < length + 4:  # a raw or remote stream may fill it in parts
                n = f.readinto(view[got:])
                if not n:
                    break
                got += n
            if got < length + 4:
                raise RemixError(uri, f"record {i}", "truncated record", _CORRUPT_FIX)
            data, foot = view[:length], view[length:]
        else:
            data = f.read(length)
            foot = f.read(4)
            if len(data) < length or len(foot) < 4:
                raise RemixError(uri, f"record {i}", "truncated record", _CORRUPT_FIX)
        if verify and masked_crc32c(data) != struct.unpack("<I", foot)[0]:
            raise RemixError(uri, f"record {i}", "bad CRC", _CORRUPT_FIX)
        yield data
        i += 1


# ----------------------------------------------------------------------------- tf.train.Example (upb)


class _Malformed(Exception):
    pass


# Feature oneof field numbers.
_BYTES, _FLOAT, _INT64 = 1, 2, 3
_KIND_NAMES = {_BYTES: "bytes_list", _FLOAT: "float_list", _INT64: "int64_list"}
_KINDS = {"bytes_list": _BYTES, "float_list": _FLOAT, "int64_list": _INT64, None: _BYTES}


class _Feature(NamedTuple):
    """One tf.train.Feature, parsed but not decoded: which list it holds and that list's message
    (a BytesList's values, or a PackedList's raw packed payloads; see proto/tf_example.proto)."""

    kind: int
    values: Any  # the upb list message


_EMPTY_LIST = _pb.BytesList()


class ExampleIndex:
    """The features of one parsed Example by name, each made a _Feature only when asked for (a
    Bridge record holds ~20; the reader reads ~12): upb's map does the lookups in C."""

    __slots__ = ("_map",)

    def __init__(self, fmap: Any):
        self._map = fmap

    def get(self, name: str) -> _Feature | None:
        feat = self._map.get(name)
        if feat is None:
            return None
        which = feat.WhichOneof("kind")
        return _Feature(_KINDS[which], getattr(feat, which) if which else _EMPTY_LIST)

    def __getitem__(self, name: str) -> _Feature:
        f = self.get(name)
        if f is None:
            raise KeyError(name)
        return f

    def __contains__(self, name: object) -> bool:
        return name in self._map

    def __iter__(self) -> Iterator[str]:
        return iter(self._map)

    def __len__(self) -> int:
        return len(self._map)

    def keys(self) -> list[str]:
        return list(self._map)

    def items(self) -> Iterator[tuple[str, _Feature]]:
        for k in self._map:
            yield k, self[k]


def parse_example_index(buf: bytes | memoryview) -> ExampleIndex:
    """Every feature of a serialized tf.train.Example, parsed by upb (C), decoded lazily by the
    decode_* functions. A record that is not an Example raises _Malformed."""
    try:
        ex = _pb.Example.FromString(buf)
    except _DecodeError as e:
        raise _Malformed(str(e) or "not a tf.train.Example") from None
    return ExampleIndex(ex.features.feature)


def _varint_size(n: int) -> int:
    return 1 if n < 0x80 else 2 if n < 0x4000 else 3 if n < 0x200000 else (n.bit_length() + 6) // 7


def _packed_chunk(lst: Any) -> bytes | None:
    """The payload of a list message holding exactly one packed chunk and nothing else (what every
    writer emits), else None."""
    chunks = lst.value
    if len(chunks) != 1:
        return None
    one = chunks[0]
    n = len(one)
    return one if lst.ByteSize() == 1 + _varint_size(n) + n else None


def _payload(f: _Feature, typed: type) -> bytes | np.ndarray:
    """A numeric list's packed payload (the chunks joined), or, when the list was (partly) written
    unpacked and so landed in the unknown fields, its values through the typed message."""
    one = _packed_chunk(f.values)
    if one is not None:
        return one
    chunks = f.values.value
    if len(chunks) != 1 and f.values.ByteSize() == sum(1 + _varint_size(len(c)) + len(c) for c in chunks):
        return b"".join(chunks)  # several packed chunks, nothing unknown beside them
    try:
        vals = typed.FromString(f.values.SerializeToString()).value
    except _DecodeError as e:
        raise _Malformed(str(e)) from None
    return np.array(vals, np.float32 if typed is _pb.FloatList else np.int64)


def decode_floats(f: _Feature) -> np.ndarray:
    """A FloatList's values as float32 (packed: one frombuffer of the raw payload)."""
    raw = _payload(f, _pb.FloatList)
    if isinstance(raw, np.ndarray):
        return raw
    if len(raw) % 4:
        raise _Malformed("packed float list length is not a multiple of 4")
    return np.frombuffer(raw, "<f4").astype(np.float32)


def _decode_varints(raw: bytes) -> np.ndarray:
    """Packed varints -> int64, vectorized (two's complement for negatives, like protobuf int64)."""
    a = np.frombuffer(raw, np.uint8)
    if a.size == 0:
        return np.zeros(0, np.int64)
    term = a < 0x80
    if term.all():
        return a.astype(np.int64)
    ends = np.flatnonzero(term)
    if ends[-1] != a.size - 1:
        raise _Malformed("truncated varint")
    starts = np.concatenate([[0], ends[:-1] + 1])
    if (ends - starts).max() > 9:
        raise _Malformed("varint too long")
    group = np.repeat(np.arange(ends.size), ends - starts + 1)  # (n_bytes,) which varint each byte is in
    shift = ((np.arange(a.size) - starts[group]) * 7).astype(np.uint64)
    vals = (a & 0x7F).astype(np.uint64) << shift
    return np.add.reduceat(vals, starts).view(np.int64)


def decode_int64s(f: _Feature) -> np.ndarray:
    raw = _payload(f, _pb.Int64List)
    if isinstance(raw, np.ndarray):
        return raw
    if raw.isascii():  # every byte < 0x80: every value is one byte (flags, small ids)
        return np.frombuffer(raw, np.uint8).astype(np.int64)
    return _decode_varints(raw)


def _int64_list(f: _Feature) -> list[int]:
    """An Int64List as Python ints (episode-level scalars: one-byte values need no numpy)."""
    raw = _payload(f, _pb.Int64List)
    if isinstance(raw, bytes) and raw.isascii():
        return list(raw)
    return (raw if isinstance(raw, np.ndarray) else _decode_varints(raw)).tolist()


def decode_bytes(f: _Feature) -> list[bytes]:
    """A BytesList's values."""
    return list(f.values.value)


def _fast_floats(fmap: Any, name: str) -> np.ndarray | None:
    """Feature `name` as float32 when it is a float list in one packed chunk: the common case in two
    calls instead of the general path's seven (a record has ~10 numeric features). None: absent or
    any other shape, which the general path decodes (and reports)."""
    feat = fmap.get(name)
    if feat is None or feat.WhichOneof("kind") != "float_list":
        return None
    one = _packed_chunk(feat.float_list)
    if one is None or len(one) % 4:
        return None
    return np.frombuffer(one, "<f4")  # (n,) read-only, over upb's copy of the chunk


def _fast_flags(fmap: Any, name: str) -> np.ndarray | None:
    """Feature `name` as uint8 when it is an int64 list of one-byte values in one packed chunk (the
    per-step flags); None otherwise (the general path decides)."""
    feat = fmap.get(name)
    if feat is None or feat.WhichOneof("kind") != "int64_list":
        return None
    one = _packed_chunk(feat.int64_list)
    if one is None or not one.isascii():
        return None
    return np.frombuffer(one, np.uint8)


def _decode_per_step(f: _Feature) -> np.ndarray:
    """A per-step scalar list (is_first, is_last, reward): float32 values, or the int64 list as it is
    decoded (one-byte flags stay uint8: the caller casts once to bool or float32)."""
    if f.kind == _INT64:
        raw = _payload(f, _pb.Int64List)
        if isinstance(raw, bytes) and raw.isascii():
            return np.frombuffer(raw, np.uint8)
        return raw if isinstance(raw, np.ndarray) else _decode_varints(raw)
    return decode_numeric(f)


def decode_numeric(f: _Feature) -> np.ndarray:
    """Any list as float32 (int64 and bool features are widened to float)."""
    if f.kind == _FLOAT:
        return decode_floats(f)
    if f.kind == _INT64:
        return decode_int64s(f).astype(np.float32)
    raise _Malformed("a bytes feature where numbers were expected")


# ----------------------------------------------------------------------------- features.json


@dataclass(frozen=True)
class FeatureSpec:
    """One leaf of features.json: flattened name, kind (tensor/image/text/...), per-step shape, dtype."""

    name: str  # e.g. "steps/observation/state"
    kind: str  # "tensor" | "image" | "text" | other TFDS class name, lower-cased
    shape: tuple[int, ...]  # per step (or per episode for episode-level features); -1 where unknown
    dtype: str
    encoding: str = "none"

    @property
    def size(self) -> int | None:
        n = 1
        for d in self.shape:
            if d < 0:
                return None
            n *= d
        return n


def _dims(node: dict[str, Any]) -> tuple[int, ...]:
    shape = node.get("shape") or {}
    out = []
    for d in shape.get("dimensions", []) or []:
        try:
            out.append(int(d))
        except (TypeError, ValueError):
            out.append(-1)
    return tuple(out)


def flatten_features(tree: dict[str, Any]) -> dict[str, FeatureSpec]:
    """features.json -> {flattened name: spec}, in the file's order."""
    out: dict[str, FeatureSpec] = {}

    def walk(node: dict[str, Any], prefix: str) -> None:
        if "featuresDict" in node:
            for k, v in (node["featuresDict"].get("features") or {}).items():
                walk(v, f"{prefix}/{k}" if prefix else k)
            return
        if "sequence" in node:
            walk(node["sequence"].get("feature") or {}, prefix)
            return
        cls = str(node.get("pythonClassName", "")).rsplit(".", 1)[-1].lower()
        if "image" in node:
            im = node["image"]
            out[prefix] = FeatureSpec(prefix, "image", _dims(im), str(im.get("dtype", "uint8")),
                                      str(im.get("encodingFormat", "jpeg")))
        elif "text" in node or cls == "text":
            out[prefix] = FeatureSpec(prefix, "text", (), "string")
        elif "tensor" in node:
            t = node["tensor"]
            out[prefix] = FeatureSpec(prefix, "tensor", _dims(t), str(t.get("dtype", "float32")),
                                      str(t.get("encoding", "none")))
        else:
            out[prefix] = FeatureSpec(prefix, cls or "unknown", (), "unknown")

    walk(tree, "")
    return out


def _categorize(specs: dict[str, FeatureSpec]) -> dict[str, list[str]]:
    obs: list[str] = []
    images: list[str] = []
    actions: list[str] = []
    for name, s in specs.items():
        if name.startswith("steps/observation/"):
            key = name[len("steps/observation/"):]
            (images if s.kind == "image" else obs).append(key)
        elif name.startswith("steps/") and s.kind == "tensor" and s.shape:
            actions.append(name[len("steps/"):])
    return {"observation": sorted(obs), "images": sorted(images), "action": sorted(actions)}


# ----------------------------------------------------------------------------- the reader


def _record_keys(index: ExampleIndex, specs: dict[str, FeatureSpec], field: str) -> list[str]:
    """Keys a record holds for one config field (for error messages): images are encoded-bytes features
    under steps/observation/, observations the numeric ones, actions numeric steps/ features outside it."""
    out = []
    for name, feat in index.items():
        spec = specs.get(name)
        is_image = spec.kind == "image" if spec is not None else feat.kind == _BYTES
        numeric = feat.kind != _BYTES or (spec is not None and spec.kind == "tensor")
        if name.startswith("steps/observation/"):
            key = name[len("steps/observation/"):]
            if (field == "images" and is_image) or (field == "observation" and numeric and not is_image):
                out.append(key)
        elif name.startswith("steps/") and field == "action" and numeric:
            out.append(name[len("steps/"):])
    return sorted(out)


_SPECS: dict[tuple[str, str], dict[str, FeatureSpec]] = {}  # (features.json URI, fingerprint) -> specs


class RldsReader:
    """SourceReader for RLDS / TFDS directories (Open X-Embodiment, Bridge)."""

    # -- locating the version directory

    def _root(self, cfg: SourceConfig) -> tuple[Any, str]:
        """The filesystem and in-filesystem path of the version directory (the one with features.json)."""
        fs, path = rio.fs_path(cfg.uri)
        path = path.rstrip("/")
        field = f"sources[{cfg.name}].uri"
        if not fs.exists(path) or not fs.isdir(path):
            raise RemixError(cfg.uri, field, "TFDS directory not found",
                             "point uri at a TFDS version directory such as .../bridge_dataset/1.0.0")
        if fs.exists(f"{path}/{FEATURES_FILE}"):
            return fs, path
        subdirs = sorted(p.rstrip("/") for p in fs.ls(path, detail=False)
                         if fs.isdir(p) and fs.exists(f"{p.rstrip('/')}/{FEATURES_FILE}"))
        if len(subdirs) == 1:
            return fs, subdirs[0]
        if len(subdirs) > 1:
            versions = ", ".join(p.rsplit("/", 1)[-1] for p in subdirs)
            raise RemixError(cfg.uri, field, f"several TFDS versions here ({versions})",
                             "point uri at one version directory")
        raise RemixError(f"{cfg.uri.rstrip('/')}/{FEATURES_FILE}", field, "features.json not found",
                         "point uri at a TFDS version directory (it holds features.json and dataset_info.json)")

    @staticmethod
    def _uri(fs: Any, path: str, like: str) -> str:
        """A path back into a URI with the source's own protocol (plain absolute path when local)."""
        if rio.is_local(like):
            return path
        return fs.unstrip_protocol(path)

    def _specs(self, cfg: SourceConfig) -> dict[str, FeatureSpec]:
        """features.json, flattened; cached by its URI and fingerprint (it is read once per shard)."""
        fs, root = self._root(cfg)
        uri = self._uri(fs, f"{root}/{FEATURES_FILE}", cfg.uri)
        key = (uri, rio.fingerprint(uri))
        hit = _SPECS.get(key)
        if hit is None:
            if len(_SPECS) >= 64:
                _SPECS.clear()
            hit = _SPECS[key] = self._read_specs(fs, root, uri)
        return hit

    @staticmethod
    def _read_specs(fs: Any, root: str, uri: str) -> dict[str, FeatureSpec]:
        try:
            with fs.open(f"{root}/{FEATURES_FILE}", "rb") as f:
                tree = json.load(f)
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise RemixError(uri, None, f"not valid JSON: {e}", "re-download the dataset's features.json") from None
        return flatten_features(tree)

    def available_keys(self, cfg: SourceConfig) -> dict[str, list[str]]:
        return _categorize(self._specs(cfg))

    # -- shards

    def list_shards(self, cfg: SourceConfig) -> list[Shard]:
        fs, root = self._root(cfg)
        info: dict[str, Any] = {}
        if fs.exists(f"{root}/{INFO_FILE}"):
            with fs.open(f"{root}/{INFO_FILE}", "rb") as f:
                try:
                    info = json.load(f)
                except (json.JSONDecodeError, UnicodeDecodeError) as e:
                    raise RemixError(self._uri(fs, f"{root}/{INFO_FILE}", cfg.uri), None, f"not valid JSON: {e}",
                                     "re-download the dataset's dataset_info.json") from None
        found: list[tuple[str, str]] = []  # (split, path)
        splits = info.get("splits") or []
        if splits:
            name = info.get("name") or root.rsplit("/", 2)[-2]
            fmt = info.get("fileFormat") or "tfrecord"
            for sp in splits:
                split = SPLIT_NAMES.get(str(sp.get("name", "")))
                if split is None:
                    continue
                template = sp.get("filepathTemplate") or DEFAULT_TEMPLATE
                lengths = sp.get("shardLengths") or []
                if not lengths:
                    found += [(split, p) for p in self._glob_split(fs, root, str(sp["name"]))]
                    continue
                n = len(lengths)
                for i in range(n):
                    fname = (template.replace("{DATASET}", name).replace("{SPLIT}", str(sp["name"]))
                             .replace("{FILEFORMAT}", fmt).replace("{SHARD_X_OF_Y}", f"{i:05d}-of-{n:05d}")
                             .replace("{SHARD_INDEX}", f"{i:05d}").replace("{NUM_SHARDS}", f"{n:05d}"))
                    p = f"{root}/{fname}"
                    if not fs.exists(p):
                        raise RemixError(self._uri(fs, p, cfg.uri), f"sources[{cfg.name}].uri",
                                         f"shard {i + 1} of {n} of split {sp['name']!r} listed in dataset_info.json is missing",
                                         "re-download the dataset or restore the shard")
                    found.append((split, p))
        else:
            for tfds_split, split in SPLIT_NAMES.items():
                found += [(split, p) for p in self._glob_split(fs, root, tfds_split)]
        if not found:
            raise RemixError(self._uri(fs, root, cfg.uri), f"sources[{cfg.name}].uri",
                             "no train or val TFRecord shards found", "check the directory holds *-train.tfrecord-* files")
        found.sort(key=lambda sp: (sp[0] != TRAIN, sp[0], sp[1].rsplit("/", 1)[-1]))
        out = []
        for split, p in found:
            uri = self._uri(fs, p, cfg.uri)
            out.append(Shard(uri=uri, fingerprint=rio.fingerprint(uri), split=split))
        return out

    @staticmethod
    def _glob_split(fs: Any, root: str, split: str) -> list[str]:
        rx = re.compile(rf"-{re.escape(split)}\.tfrecord(-\d+-of-\d+)?$")
        return sorted(p for p in fs.ls(root, detail=False) if rx.search(p.rsplit("/", 1)[-1]))

    # -- episodes

    def read_shard(self, cfg: SourceConfig, shard: Shard) -> Iterator[Episode]:
        specs = self._specs(cfg)
        fs, path = rio.fs_path(shard.uri)
        fname = path.rstrip("/").rsplit("/", 1)[-1]
        split = shard.split or ""
        try:
            # local: the builtin file object (fsspec's local wrapper costs a Python call per read, 3 a record)
            f = fs.open(path, "rb", block_size=1 << 22) if not rio.is_local(shard.uri) else open(path, "rb")
        except FileNotFoundError:
            raise RemixError(shard.uri, None, "shard not found", "re-run list_shards; the shard was removed") from None
        with f:
            for i, rec in enumerate(iter_records(f, shard.uri, reuse=True)):
                try:
                    ep = self._episode(cfg, specs, rec, shard.uri, i)
                except _Malformed as e:
                    raise RemixError(shard.uri, f"record {i}", f"malformed tf.train.Example ({e})", _CORRUPT_FIX) from None
                except (IndexError, UnicodeDecodeError) as e:
                    raise RemixError(shard.uri, f"record {i}", f"malformed tf.train.Example ({type(e).__name__})",
                                     _CORRUPT_FIX) from None
                ep.episode = f"{cfg.name}/{split}/{fname}/{i}"
                ep.split = shard.split
                yield ep

    def _episode(self, cfg: SourceConfig, specs: dict[str, FeatureSpec], rec: bytes | memoryview, uri: str,
                 i: int) -> Episode:
        index = parse_example_index(rec)
        src = f"sources[{cfg.name}]"

        def need(name: str, field: str, prefix: str, what: str) -> _Feature:
            feat = index.get(name)
            if feat is None:
                have = ", ".join(_record_keys(index, specs, field)) or "none"
                raise RemixError(uri, f"{src}.{field}", f"{what} {name[len(prefix):]!r} not in record {i}",
                                 f"use one of: {have}")
            return feat

        def numeric(name: str, feat: _Feature) -> np.ndarray:
            spec = specs.get(name)
            if feat.kind == _BYTES and spec is not None and spec.kind == "tensor":
                # encoding="bytes" tensors: each step's array serialized as raw bytes
                raw = b"".join(decode_bytes(feat))
                return np.frombuffer(raw, np.dtype(spec.dtype).newbyteorder("<")).astype(np.float32)
            return decode_numeric(feat)

        fmap = index._map
        # action: (T, A); its length fixes T when features.json gives the per-step size
        aname = f"steps/{cfg.action_key}"
        flat = _fast_floats(fmap, aname)
        if flat is None:
            flat = numeric(aname, need(aname, "action", "steps/", "action"))
        per_step: dict[str, np.ndarray] = {}  # per-step scalars decoded once (T and the flags)
        T = self._length(index, per_step)
        aspec = specs.get(aname)
        A = aspec.size if aspec is not None else None
        if A is None or A == 0:
            if T is None or T == 0:
                raise RemixError(uri, f"{src}.action", f"cannot tell the action width of record {i}",
                                 "features.json must give the action's shape")
            A = flat.size // T
        if T is None:
            T = flat.size // A
        if flat.size != T * A:
            raise RemixError(uri, f"{src}.action", f"record {i} holds {flat.size} action values, not T*A = {T}*{A}",
                             _CORRUPT_FIX)
        action = flat.reshape(T, A)  # (T, A)

        observations: dict[str, np.ndarray] = {}
        for key in cfg.observation:
            name = f"steps/observation/{key}"
            v = _fast_floats(fmap, name)
            if v is None:
                v = numeric(name, need(name, "observation", "steps/observation/", "observation"))
            ospec = specs.get(name)
            D = ospec.size if ospec is not None and ospec.size is not None else (v.size // T if T else 0)
            if v.size != T * D:
                raise RemixError(uri, f"{src}.observation", f"record {i}: {key!r} has {v.size} values, not T*D = {T}*{D}",
                                 _CORRUPT_FIX)
            observations[key] = v.reshape(T, D)  # (T, D)

        images: dict[str, list[bytes]] = {}
        blank: list[str] = []
        for cam in cfg.images:
            name = f"steps/observation/{cam}"
            msg = fmap.get(name)
            if msg is not None and msg.WhichOneof("kind") == "bytes_list":
                frames = list(msg.bytes_list.value)
            else:
                feat = need(name, "images", "steps/observation/", "camera")
                if feat.kind != _BYTES:
                    raise RemixError(uri, f"{src}.images", f"{cam!r} is a {_KIND_NAMES[feat.kind]}, not encoded frames",
                                     "list it under observation instead")
                frames = decode_bytes(feat)
            if len(frames) != T:
                raise RemixError(uri, f"{src}.images", f"record {i}: camera {cam!r} has {len(frames)} frames, not T={T}",
                                 _CORRUPT_FIX)
            images[cam] = frames
            if frames and _all_blank(frames):
                blank.append(cam)

        task = None
        tkey = cfg.task_key
        if tkey:
            tfeat = index.get(f"steps/{tkey}")
            if tfeat is not None and tfeat.kind == _BYTES:
                vals = decode_bytes(tfeat)
                if vals and vals.count(vals[0]) == len(vals):  # one instruction for the episode: decoded once
                    task = [vals[0].decode("utf-8", "replace")] * len(vals)
                else:
                    task = [b.decode("utf-8", "replace") for b in vals]
                if len(task) != T:
                    raise RemixError(uri, f"{src}.task", f"record {i}: {len(task)} instructions, not T={T}", _CORRUPT_FIX)
            elif (mfeat := index.get(f"episode_metadata/{tkey}")) is not None and mfeat.kind == _BYTES:
                vals = decode_bytes(mfeat)
                task = [vals[0].decode("utf-8", "replace") if vals else ""] * T
            elif cfg.task is not None:
                have = ", ".join(sorted(k.split("/", 1)[1] for k in index if index[k].kind == _BYTES and k.count("/") == 1
                                        and k.split("/", 1)[0] in ("steps", "episode_metadata")))
                raise RemixError(uri, f"{src}.task", f"task key {tkey!r} not in record {i}", f"use one of: {have or 'none'}")

        def flags(name: str, dtype: type) -> np.ndarray | None:
            v = per_step.get(name)
            if v is None:
                v = _fast_flags(fmap, name) if dtype is bool else _fast_floats(fmap, name)
            if v is None:
                feat = index.get(name)
                if feat is None:
                    return None
                v = _decode_per_step(feat)
            if v.size != T:
                raise RemixError(uri, f"record {i}", f"{name} has {v.size} values, not T={T}", _CORRUPT_FIX)
            return v.astype(dtype, copy=False)

        return Episode(
            episode="",
            action=action,
            observations=observations,
            images=images,
            task=task,
            is_first=flags("steps/is_first", bool),
            is_last=flags("steps/is_last", bool),
            reward=flags("steps/reward", np.float32),
            fields=_MetadataFields(index, uri, i),
            blank_cameras=tuple(blank),
        )

    @staticmethod
    def _length(index: ExampleIndex, per_step: dict[str, np.ndarray]) -> int | None:
        """T from a per-step scalar (is_first, is_last, reward), when the record has one; the decoded
        values are kept in `per_step` for the flags."""
        v = _fast_flags(index._map, "steps/is_first")
        if v is not None:
            per_step["steps/is_first"] = v
            return int(v.size)
        for name in ("steps/is_first", "steps/is_last", "steps/reward", "steps/discount"):
            feat = index.get(name)
            if feat is not None and feat.kind != _BYTES:
                per_step[name] = v = _decode_per_step(feat)
                return int(v.size)
        return None


class _MetadataFields(Mapping[str, str]):
    """A record's `episode_metadata/*` features as strings, sorted by name, decoded on first use:
    only domain rules (`field:<name>`) read them, and decoding them (~7 per Bridge record) was a
    fifth of the reader's time."""

    def __init__(self, index: ExampleIndex, uri: str, i: int):
        self._index: ExampleIndex | None = index
        self._where = (uri, i)
        self._fields: dict[str, str] = {}

    def _decoded(self) -> dict[str, str]:
        index = self._index
        if index is None:
            return self._fields
        fields: dict[str, str] = {}
        try:
            for name in index:
                if not name.startswith("episode_metadata/"):
                    continue
                feat = index[name]
                if feat.kind == _BYTES:
                    vals = [b.decode("utf-8", "replace") for b in decode_bytes(feat)]
                elif feat.kind == _INT64:
                    vals = [str(x) for x in _int64_list(feat)]
                else:
                    vals = [repr(float(x)) for x in decode_floats(feat)]
                fields[name] = vals[0] if len(vals) == 1 else ",".join(vals)
        except _Malformed as e:
            uri, i = self._where
            raise RemixError(uri, f"record {i}", f"malformed tf.train.Example ({e})", _CORRUPT_FIX) from None
        self._fields, self._index = dict(sorted(fields.items())), None  # lets the parsed record go
        return self._fields

    def __getitem__(self, name: str) -> str:
        return self._decoded()[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._decoded())

    def __len__(self) -> int:
        return len(self._decoded())

    def __repr__(self) -> str:
        return repr(self._decoded())


_BLANK_CACHE: dict[bytes, tuple[int, ...]] = {}  # encoded blank frames seen before -> their colour
_BLANK_CACHE_MAX = 256
_BLANK_CACHE_MAX_BYTES = 1 << 16


def _frame_colour(b: bytes) -> tuple[int, ...] | None:
    """The constant colour a frame decodes to, or None when it is not one colour (or not decodable).

    A JPEG is first decoded at 1/8 scale (DC coefficients only, much cheaper): a constant image has
    a constant DC image, so a non-constant draft already proves the frame real. Only frames that
    pass are decoded in full, and blank frames are remembered by their bytes (cameras that are off
    write the same bytes in every episode).
    """
    from PIL import Image

    hit = _BLANK_CACHE.get(b)
    if hit is not None:
        return hit
    if _jpeg_has_detail(b):
        return None
    try:
        with Image.open(io.BytesIO(b)) as im:
            if im.format == "JPEG":
                im.draft(im.mode, (max(1, im.size[0] // 8), max(1, im.size[1] // 8)))
                if not _constant(im.getextrema(), BLANK_TOLERANCE + 1):
                    return None
        with Image.open(io.BytesIO(b)) as im:
            ext = im.getextrema()
    except Exception:  # an undecodable frame is not a blank camera; the frames are kept as they are
        return None
    if not _constant(ext, BLANK_TOLERANCE):
        return None
    if isinstance(ext[0], int):
        ext = (ext,)
    colour = tuple(int(lo) for lo, _ in ext)
    if len(b) <= _BLANK_CACHE_MAX_BYTES:
        if len(_BLANK_CACHE) >= _BLANK_CACHE_MAX:
            _BLANK_CACHE.clear()
        _BLANK_CACHE[bytes(b)] = colour  # a copy: a view would keep its whole record alive
    return colour


_JPEG_HEADERS: dict[bytes, int] = {}  # JPEG bytes up to the scan data -> blocks (see _jpeg_has_detail)
_JPEG_HEADER_SIZES: list[int] = []  # the distinct lengths of those headers
_JPEG_HEADERS_MAX = 8  # a few cameras per source; a miss costs one slice per entry


def _remember_header(header: bytes, blocks: int) -> None:
    if len(_JPEG_HEADERS) >= _JPEG_HEADERS_MAX:
        _JPEG_HEADERS.clear()
        _JPEG_HEADER_SIZES.clear()
    _JPEG_HEADERS[header] = blocks
    if len(header) not in _JPEG_HEADER_SIZES:
        _JPEG_HEADER_SIZES.append(len(header))


def _jpeg_has_detail(b: bytes) -> bool:
    """True when a baseline JPEG's entropy-coded data is too long for a constant image (no decode needed).

    A constant block has zero AC coefficients, so it costs at most a DC code and an end-of-block
    code: <= 4 bytes, 8 with 0xFF byte stuffing. A scan longer than 8 bytes per block (+ slack)
    therefore holds detail. False means "unknown": the caller decodes. Progressive JPEGs, restart
    intervals and anything unparsed answer False.

    The walk up to the scan depends on those header bytes alone, and a camera's frames share them:
    a header seen before (every byte the walk read lies in it) gives its block count from a cache.
    """
    n = len(b)
    for size in _JPEG_HEADER_SIZES:
        hit = _JPEG_HEADERS.get(bytes(b[:size]))  # bytes: comparing memoryviews goes value by value
        if hit is not None:
            return n - size > 8 * hit + 64
    if n < 4 or b[0] != 0xFF or b[1] != 0xD8:
        return False
    pos = 2
    blocks = 0
    reach = 0  # one past the last byte the frame header reads
    while pos + 4 <= n:
        if b[pos] != 0xFF:
            return False
        marker = b[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        seg = (b[pos + 2] << 8) | b[pos + 3]
        if marker in (0xC0, 0xC1):  # baseline / extended sequential frame header
            if pos + 10 > n:
                return False
            h = (b[pos + 5] << 8) | b[pos + 6]
            w = (b[pos + 7] << 8) | b[pos + 8]
            nc = b[pos + 9]
            if pos + 10 + 3 * nc > n or nc == 0:
                return False
            reach = max(reach, pos + 10 + 3 * nc)
            samp = [(b[pos + 11 + 3 * k] >> 4, b[pos + 11 + 3 * k] & 15) for k in range(nc)]
            hmax = max(x for x, _ in samp) or 1
            vmax = max(y for _, y in samp) or 1
            mcus = -(-w // (8 * hmax)) * -(-h // (8 * vmax))
            blocks = mcus * sum(x * y for x, y in samp) if nc > 1 else -(-w // 8) * -(-h // 8)
        elif 0xC2 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # progressive, lossless, arithmetic
            return False
        elif marker == 0xDD:  # restart interval
            return False
        elif marker == 0xDA:  # start of scan: the rest is entropy-coded data (+ EOI)
            if blocks == 0:
                return False
            start = pos + 2 + seg
            if seg >= 2 and reach <= start:
                _remember_header(bytes(b[:start]), blocks)  # a copy, not a view into the record
            return n - start > 8 * blocks + 64
        pos += 2 + seg
    return False


def _constant(ext: Any, tol: int) -> bool:
    if isinstance(ext[0], int):  # single-band image: (lo, hi)
        ext = (ext,)
    return all(hi - lo <= tol for lo, hi in ext)


def _all_blank(frames: list[bytes]) -> bool:
    """True when every frame decodes to one and the same constant colour (stops at the first real frame)."""
    if frames and _jpeg_has_detail(frames[0]):  # a real camera, told from its first frame's length (no hashing)
        return False
    if frames and frames.count(frames[0]) == len(frames):  # a camera that is off writes one frame throughout
        return _frame_colour(frames[0]) is not None
    colour: tuple[int, ...] | None = None
    seen: set[bytes] = set()
    for b in frames:
        if b in seen:  # identical encoded bytes decode identically
            continue
        seen.add(b)
        c = _frame_colour(b)
        if c is None:
            return False
        if colour is None:
            colour = c
        elif len(c) != len(colour) or any(abs(x - y) > BLANK_TOLERANCE for x, y in zip(colour, c)):
            return False
    return True


READER = RldsReader()
