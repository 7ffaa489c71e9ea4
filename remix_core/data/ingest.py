"""Ingestion: sources -> the steps table (Parquet, partitioned by domain) + a manifest.

Layout under the run's output URI:

    ingest/steps/domain=<safe name>/part-<shard key>.parquet   one file per (shard, domain)
    ingest/manifest.json                                       what is there, and why

The shard key is a short digest of (source name, shard URI), so a shard always writes the same
file names and a re-read replaces its own files.

Incremental and independent: `ingest_shard` reads one shard (memory bounded by that shard),
validates it and writes its part files with each episode's *base* split (the source's own split
where it has one, else the stable hash of the episode id). It needs nothing from other shards, so
a Prefect task can map it over shards. `finalize` then merges the shard results into the
manifest. The one cross-shard rule, "every domain with >= 2 episodes has a val and a train
episode", is decided from per-file summaries (counts and the two override candidates) and
applied as at most one `split_overrides` entry per domain; only the part files holding an
overridden (or no longer overridden) episode are rewritten, atomically. A shard whose
(URI, fingerprint, source config) is unchanged is never re-read.

Nothing half-written: a shard's files are written only after the whole shard was read and
checked, each atomically; a failure removes the files written by that run for shards the old
manifest does not list, and the manifest is written last (so it is never updated by a failed run).
Caveat: a *changed* shard's re-read overwrites its own (same-named) files before the manifest is
written; if the run then fails, the old manifest's digests for those files are stale until the
next run, which re-reads that shard because its fingerprint still differs from the manifest's.

Read the part files with `steps_files(output_uri)` and polars/pyarrow without hive
partitioning: the `domain` column holds the real name, the folder only its safe form.
"""

from __future__ import annotations

import functools
import hashlib
import itertools
import json
import logging
import os
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import FIRST_EXCEPTION, ThreadPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from remix_core.runtime import integrity, io, schema
from remix_core.runtime.config import Config, NanPolicy, SourceConfig
from remix_core.data.domains import DomainMismatch, DomainRule, SplitSummary, base_split, domain_paths, episode_hash, \
    finalize_splits
from remix_core.runtime.errors import RemixError
from remix_core.data.sources.base import Episode, Shard, SourceReader
from remix_core.runtime.schema import INGEST

FORMAT_VERSION = 2  # 2: train_candidates (min_val_episodes) in place of min_train

# Camera frames (~95% of the bytes) are already JPEG/PNG: stored as they are (no compression, plain
# encoding, no min/max statistics), except that a camera whose frames repeat (a blank camera writes
# one frame every step) is dictionary-encoded. The small columns use snappy in state-only files (it
# saves ~15% of a state-only table), none beside cameras: on the Bridge shard snappy saved 4 KB of a
# 2.9 MB part file (0.14%) for ~0.3 ms of encoding per file (3% of the shard's ingest), zstd-3 2 KB
# for 0.35 ms of codec set-up; zstd on the frames cost most of the write time and saved ~nothing.
PARQUET_COMPRESSION = "snappy"
PART_DIGEST = io.XXH3  # see io.DIGEST_ALGORITHMS: the part files are the bulk of what is hashed
ROW_GROUP_BYTES = 64 << 20  # target uncompressed bytes per row group
ROW_GROUP_MIN, ROW_GROUP_MAX = 256, 65536

Progress = Callable[[int, int, str], None]  # (shards done, shards to read, shard uri)


# --- results --------------------------------------------------------------------------------


@dataclass
class PartFile:
    """One written part file (one shard x one domain) and its base-split summary."""

    path: str  # relative to the run's output URI
    uri: str
    digest: str  # "xxh3-128:<hex>" (io.digest_algorithm); older manifests: "blake3:<hex>", or sha256: <hex>
    rows: int
    domain: str
    action_dim: int
    observation: dict[str, int]  # key -> dim
    images: list[str]
    has_task: bool
    episodes: int
    train_episodes: int  # base split counts (before split_overrides)
    val_episodes: int
    train_steps: int
    val_steps: int
    train_candidates: list[list[Any]]  # [hash, episode, steps] of the smallest-hash base-train episodes, sorted
    max_val: list[Any] | None  # [hash, episode, steps] of the largest-hash base-val episode
    applied_overrides: dict[str, str] = field(default_factory=dict)  # episode -> split written in the file

    def summary(self) -> SplitSummary:
        return SplitSummary(self.train_episodes, self.val_episodes,
                            tuple((c[0], c[1]) for c in self.train_candidates),
                            (self.max_val[0], self.max_val[1]) if self.max_val else None,
                            max(1, len(self.train_candidates)))

    def candidate_steps(self, episode: str) -> int | None:
        for c in (*self.train_candidates, self.max_val):
            if c and c[1] == episode:
                return int(c[2])
        return None


@dataclass
class ShardResult:
    """What `ingest_shard` returns and the manifest keeps per shard (plain data: picklable, JSON-able)."""

    source: str
    uri: str
    key: str
    fingerprint: str
    source_digest: str
    rows: int
    episodes: int
    files: list[PartFile]
    blank_cameras: list[str]
    rejected: list[dict[str, str]]  # {episode, domain, reason}
    source_uri: str = ""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ShardResult:
        d = dict(d)
        d["files"] = [PartFile(**_renamed_digest(f)) for f in d["files"]]
        return cls(**d)


def _renamed_digest(f: Mapping[str, Any]) -> dict[str, Any]:
    """A manifest's part file before BLAKE3 ("sha256": bare hex) in today's form ("digest"): the
    value is kept as it is, so it verifies as the sha256 it is (io.digest_algorithm)."""
    if "sha256" not in f:
        return dict(f)
    out = {k: v for k, v in f.items() if k != "sha256"}
    out["digest"] = f["sha256"]
    return out


@dataclass
class IngestPlan:
    """Which shards to read, which to keep from the old manifest (and the old manifest itself)."""

    to_read: list[tuple[SourceConfig, Shard]]
    keep: list[ShardResult]
    current_keys: list[str]  # every current shard, in source then listing order
    old: dict[str, Any] | None
    readers: dict[str, SourceReader]


# --- small helpers --------------------------------------------------------------------------


def shard_key(source_name: str, shard_uri: str) -> str:
    return hashlib.sha256(f"{source_name}\0{shard_uri}".encode()).hexdigest()[:16]


def source_digest(src: SourceConfig, nan_policy: NanPolicy) -> str:
    """What a shard's content depends on besides its bytes: a change re-reads the source's shards."""
    blob = json.dumps({"source": src.model_dump(mode="json"), "nan_policy": NanPolicy(nan_policy).value,
                       "version": FORMAT_VERSION}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def manifest_uri(output_uri: str) -> str:
    return io.join(output_uri, INGEST, schema.MANIFEST_FILE)


def load_manifest(output_uri: str) -> dict[str, Any] | None:
    uri = manifest_uri(output_uri)
    return io.read_json(uri) if io.exists(uri) else None


def steps_files(output_uri: str, domain: str | None = None) -> list[str]:
    """Full URIs of the steps-table part files the manifest lists (optionally one domain's)."""
    man = load_manifest(output_uri)
    if man is None:
        raise RemixError(manifest_uri(output_uri), None, "no ingest manifest", "run the ingest stage first")
    return sorted(io.join(output_uri, f["path"]) for s in man["shards"] for f in s["files"]
                  if domain is None or f["domain"] == domain)


def _steps_schema(obs: Mapping[str, int], images: Sequence[str]) -> pa.Schema:
    return _schema_for(tuple(sorted(obs)), tuple(sorted(images)))


@functools.lru_cache(maxsize=64)
def _schema_for(obs: tuple[str, ...], images: tuple[str, ...]) -> pa.Schema:
    """The steps table's schema for sorted observation keys and cameras (cached: built per shard)."""
    fields = [pa.field(schema.DOMAIN, pa.string()), pa.field(schema.EPISODE, pa.string()),
              pa.field(schema.T, pa.int32()), pa.field(schema.SPLIT, pa.string()),
              pa.field(schema.ACTION, pa.list_(pa.float32()))]
    fields += [pa.field(schema.obs_col(k), pa.list_(pa.float32())) for k in obs]
    fields += [pa.field(schema.image_col(c), pa.binary()) for c in images]
    fields += [pa.field(schema.TASK, pa.string(), nullable=True), pa.field(schema.IS_FIRST, pa.bool_()),
               pa.field(schema.IS_LAST, pa.bool_()), pa.field(schema.REWARD, pa.float32())]
    return pa.schema(fields)


def _list_array(x: np.ndarray) -> pa.ListArray:
    """(T, D) float32 -> list<float32> of T rows."""
    t, d = x.shape
    offsets = pa.array(np.arange(t + 1, dtype=np.int32) * np.int32(d), type=pa.int32())
    return pa.ListArray.from_arrays(offsets, pa.array(np.ascontiguousarray(x, dtype=np.float32).reshape(-1)))


def _write_table(uri: str, table: pa.Table, repeating: Sequence[str] = ()) -> str:
    """Write one part file atomically; returns its digest (PART_DIGEST). `repeating`: image columns whose frames
    repeat (blank cameras), dictionary-encoded; see PARQUET_COMPRESSION."""
    rows = max(table.num_rows, 1)
    per_row = max(table.get_total_buffer_size() // rows, 1)
    group = int(min(ROW_GROUP_MAX, max(ROW_GROUP_MIN, ROW_GROUP_BYTES // per_row)))
    images = [n for n in table.column_names if n.startswith(schema.IMAGE_PREFIX)]
    use_dict = [n for n in table.column_names if n in (schema.DOMAIN, schema.EPISODE, schema.SPLIT, schema.TASK)]
    use_dict += [n for n in images if n in repeating]
    # Options go by Parquet leaf path: a list column's values are "<name>.list.element".
    leaf = {n: f"{n}.list.element" if pa.types.is_list(table.schema.field(n).type) else n for n in table.column_names}
    small = "none" if images else PARQUET_COMPRESSION
    compression = {leaf[n]: ("none" if n in images else small) for n in table.column_names}
    stats = [n for n in table.column_names if n not in images and leaf[n] == n]  # scalar columns only
    return io.write_parquet(uri, table, compression=compression, row_group_size=group, use_dictionary=use_dict,
                            write_statistics=stats, digest=PART_DIGEST)


def _dictionary_columns(meta: pq.FileMetaData) -> list[str]:
    """Columns of a written part file that are dictionary-encoded (to rewrite it the same way)."""
    if meta.num_row_groups == 0:
        return []
    rg = meta.row_group(0)
    return [rg.column(i).path_in_schema for i in range(rg.num_columns) if "RLE_DICTIONARY" in rg.column(i).encodings]


def _binary_array(frames: list[bytes]) -> pa.Array:
    """Encoded frames -> one binary array whose values buffer is allocated once, at its final size
    (pa.array grows it by doubling: copies, and fresh pages to fault in)."""
    lens = np.fromiter(map(len, frames), np.int64, len(frames))
    offsets = np.zeros(len(frames) + 1, np.int64)
    np.cumsum(lens, out=offsets[1:])
    if offsets[-1] >= 1 << 31:  # past int32 offsets: pa.array chunks it (and the batch refuses it, as before)
        return pa.array(frames, pa.binary())
    values = b"".join(frames)
    return pa.Array.from_buffers(pa.binary(), len(frames), [None, pa.py_buffer(offsets.astype(np.int32)),
                                                            pa.py_buffer(values)])


# --- one shard ------------------------------------------------------------------------------


class _DomainBuffer:
    """One domain's episodes of one shard. Each episode is checked and kept as its numpy arrays and
    frame lists; they are joined into one record batch per FLUSH_BYTES (building Arrow columns costs
    per call, not per row, so one call per column per batch instead of per episode), freed once written."""

    FLUSH_BYTES = 64 << 20  # keeps every batch's int32 offsets far from overflow

    def __init__(self, domain: str, ep: Episode, obs: dict[str, int], images: list[str], keep: int = 1):
        self.domain = domain
        self.first = ep.episode
        self.action_dim = int(ep.action.shape[1])
        self.obs = obs
        self.images = images
        self.schema = _steps_schema(obs, images)
        self.batches: list[pa.RecordBatch] = []
        self.summary = SplitSummary()
        self.steps = {schema.TRAIN: 0, schema.VAL: 0}
        self.keep = max(1, keep)  # train candidates to keep for the val floor
        self.train_candidates: list[list[Any]] = []
        self.max_val: list[Any] | None = None
        self.has_task = False
        self.rows = 0
        self._pending: list[_Pending] = []
        self._pending_bytes = 0
        self.blank = set(images)  # cameras blank in every episode so far

    def add(self, ep: Episode, split: str, obs: dict[str, np.ndarray], file: str) -> None:
        t = ep.length
        if int(ep.action.shape[1]) != self.action_dim:
            raise RemixError(file, "action", f"domain {self.domain!r}: episode {ep.episode!r} has action dim "
                             f"{ep.action.shape[1]}, episode {self.first!r} has {self.action_dim}",
                             "give every episode of a domain the same action layout, or split them into domains")
        for k, v in obs.items():
            if v.shape[1] != self.obs[k]:
                raise RemixError(file, schema.obs_col(k), f"domain {self.domain!r}: episode {ep.episode!r} has dim "
                                 f"{v.shape[1]}, episode {self.first!r} has {self.obs[k]}",
                                 "give every episode of a domain the same observation layout")
        first = np.zeros(t, bool) if ep.is_first is None else np.asarray(ep.is_first, bool).reshape(-1)
        last = np.zeros(t, bool) if ep.is_last is None else np.asarray(ep.is_last, bool).reshape(-1)
        if ep.is_first is None:
            first[0] = True
        if ep.is_last is None:
            last[-1] = True
        reward = np.zeros(t, np.float32) if ep.reward is None else np.asarray(ep.reward, np.float32).reshape(-1)
        for name, arr in ((schema.IS_FIRST, first), (schema.IS_LAST, last), (schema.REWARD, reward)):
            if arr.shape[0] != t:
                raise RemixError(file, name, f"episode {ep.episode!r} has {arr.shape[0]} values for {t} steps",
                                 "the reader must give one value per step")
        frames = [ep.images[c] for c in sorted(self.images)]
        if ep.task is not None:
            self.has_task = True
        if self.blank:
            self.blank.intersection_update(ep.blank_cameras)
        self._pending.append(_Pending(ep.episode, split, t, ep.action, [obs[k] for k in sorted(self.obs)], frames,
                                      ep.task, first, last, reward))
        self._pending_bytes += ep.action.nbytes + sum(v.nbytes for v in obs.values()) + sum(
            map(len, itertools.chain.from_iterable(frames)))
        if self._pending_bytes >= self.FLUSH_BYTES:
            self.flush()
        self.rows += t
        h = episode_hash(ep.episode)
        self.summary.add(ep.episode, split, h)
        self.steps[split] += t
        if split == schema.VAL:
            if self.max_val is None or (h, ep.episode) > (self.max_val[0], self.max_val[1]):
                self.max_val = [h, ep.episode, t]
        else:
            self.train_candidates = sorted([*self.train_candidates, [h, ep.episode, t]])[: self.keep]

    def flush(self) -> None:
        """The pending episodes -> one record batch (rows in arrival order)."""
        eps, self._pending, self._pending_bytes = self._pending, [], 0
        if not eps:
            return
        lens = np.fromiter((p.t for p in eps), np.int64, len(eps))  # (E,)
        rows = int(lens.sum())
        which = pa.array(np.repeat(np.arange(len(eps), dtype=np.int32), lens))  # (rows,) episode of each row
        starts = np.repeat(np.cumsum(lens) - lens, lens)  # (rows,) first row of each row's episode
        cols: list[pa.Array] = [
            pa.repeat(pa.scalar(self.domain, pa.string()), rows),
            pa.array([p.episode for p in eps], pa.string()).take(which),
            pa.array((np.arange(rows) - starts).astype(np.int32)),
            pa.array([p.split for p in eps], pa.string()).take(which),
            _list_array(np.concatenate([p.action for p in eps])),
        ]
        cols += [_list_array(np.concatenate([p.obs[j] for p in eps])) for j in range(len(self.obs))]
        cols += [_binary_array(list(itertools.chain.from_iterable(p.frames[j] for p in eps)))
                 for j in range(len(self.images))]
        if any(p.task is not None for p in eps):
            tasks = list(itertools.chain.from_iterable(p.task if p.task is not None else [None] * p.t for p in eps))
            try:
                cols.append(pa.array(tasks, pa.string()))
            except (pa.ArrowInvalid, pa.ArrowTypeError):  # a reader gave non-str instructions (numpy str_, ...)
                cols.append(pa.array([None if s is None else str(s) for s in tasks], pa.string()))
        else:
            cols.append(pa.nulls(rows, pa.string()))
        cols += [pa.array(np.concatenate([p.first for p in eps])), pa.array(np.concatenate([p.last for p in eps])),
                 pa.array(np.concatenate([p.reward for p in eps]))]
        self.batches.append(pa.RecordBatch.from_arrays(cols, schema=self.schema))

    def table(self) -> pa.Table:
        self.flush()
        table = pa.Table.from_batches(self.batches, schema=self.schema)
        self.batches = []
        return table


@dataclass
class _Pending:
    """One checked episode waiting in a _DomainBuffer: per-step arrays, T rows each."""

    episode: str
    split: str
    t: int
    action: np.ndarray  # (T, A) float32
    obs: list[np.ndarray]  # per sorted observation key: (T, D) float32
    frames: list[list[bytes]]  # per sorted camera: T encoded frames
    task: list[str] | None
    first: np.ndarray  # (T,) bool
    last: np.ndarray  # (T,) bool
    reward: np.ndarray  # (T,) float32


@functools.lru_cache(maxsize=256)
def _short_keys(keys: tuple[str, ...]) -> tuple[str, ...]:
    """The configured keys as the steps table names them (asked once per episode: cached)."""
    return tuple(schema.short_key(k) for k in keys)


def _check_episode(src: SourceConfig, ep: Episode, file: str) -> tuple[dict[str, np.ndarray], list[str]]:
    """Requested keys exist and every per-step array has T rows; returns (observations, cameras)."""
    act = np.asarray(ep.action)
    if act.ndim != 2:
        raise RemixError(file, f"sources[{src.name}].action",
                         f"episode {ep.episode!r}: action has shape {act.shape}, expected (T, A)",
                         "point action at a per-step vector key")
    ep.action = act.astype(np.float32, copy=False)
    t = ep.length
    want_obs = list(_short_keys(tuple(src.observation))) or sorted(ep.observations)
    missing = [k for k in want_obs if k not in ep.observations]
    if missing:
        raise RemixError(file, f"sources[{src.name}].observation",
                         f"episode {ep.episode!r} has no observation key(s) {missing} "
                         f"(has: {', '.join(sorted(ep.observations)) or 'none'})", "list keys the source has")
    obs: dict[str, np.ndarray] = {}
    for k in want_obs:
        v = np.asarray(ep.observations[k], dtype=np.float32)
        v = v.reshape(t, -1) if v.ndim != 2 and v.shape[:1] == (t,) else v
        if v.ndim != 2 or v.shape[0] != t:
            raise RemixError(file, schema.obs_col(k), f"episode {ep.episode!r}: shape {v.shape}, expected ({t}, D)",
                             "the reader must give one vector per step")
        obs[k] = v
    want_img = list(_short_keys(tuple(src.images))) or sorted(ep.images)
    missing = [c for c in want_img if c not in ep.images]
    if missing:
        raise RemixError(file, f"sources[{src.name}].images",
                         f"episode {ep.episode!r} has no camera(s) {missing} "
                         f"(has: {', '.join(sorted(ep.images)) or 'none'})", "list cameras the source has")
    for c in want_img:
        if len(ep.images[c]) != t:
            raise RemixError(file, schema.image_col(c), f"episode {ep.episode!r}: {len(ep.images[c])} frames "
                             f"for {t} steps", "the reader must give one frame per step")
    if ep.task is not None and len(ep.task) != t:
        raise RemixError(file, schema.TASK, f"episode {ep.episode!r}: {len(ep.task)} task strings for {t} steps",
                         "the reader must give one task string per step")
    return obs, want_img


def _non_finite(action: np.ndarray) -> str | None:
    finite = np.isfinite(action)
    if finite.all():
        return None
    bad = ~finite
    steps = np.nonzero(bad.any(axis=1))[0]
    return (f"non-finite action ({int(np.isnan(action).sum())} NaN, {int(np.isinf(action).sum())} inf) "
            f"at steps {steps[:5].tolist()}{'...' if len(steps) > 5 else ''}")


def ingest_shard(source_cfg: SourceConfig, shard: Shard, out_uri: str, *,
                 nan_policy: NanPolicy | str = NanPolicy.REJECT_EPISODE,
                 reader: SourceReader | None = None) -> ShardResult:
    """Read, check and write one shard under `out_uri` (the run's output URI); a pure function of its inputs.

    Writes one part file per domain, only after the whole shard was read and checked; a failure
    leaves none of this call's files under a final name.
    """
    from remix_core.data.sources import reader_for
    from remix_core.data.sources.guard import guarded

    src = source_cfg
    nan_policy = NanPolicy(nan_policy)
    reader = guarded(reader, src.format) if reader is not None else reader_for(src.format)
    rule = DomainRule(src)
    key = shard_key(src.name, shard.uri)
    buffers: dict[str, _DomainBuffer] = {}
    rejected: list[dict[str, str]] = []
    mismatches: list[DomainMismatch] = []
    seen: set[str] = set()
    blank: set[str] = set()
    n_read = 0
    for ep in reader.read_shard(src, shard):
        n_read += 1
        if ep.episode in seen:
            raise RemixError(shard.uri, schema.EPISODE, f"episode id {ep.episode!r} appears twice",
                             "the reader must give unique episode ids")
        seen.add(ep.episode)
        try:
            domain = rule(ep)
        except DomainMismatch as e:
            mismatches.append(e)
            continue
        if np.asarray(ep.action).shape[:1] == (0,):
            rejected.append({"episode": ep.episode, "domain": domain, "reason": "no steps"})
            continue
        obs, cams = _check_episode(src, ep, shard.uri)
        blank.update(ep.blank_cameras)
        reason = _non_finite(ep.action)
        if reason is not None:
            if nan_policy is NanPolicy.FAIL:
                raise RemixError(shard.uri, "action", f"episode {ep.episode!r}: {reason}",
                                 "fix the source data, or set ingest.nan_policy = 'reject_episode' to skip it")
            rejected.append({"episode": ep.episode, "domain": domain, "reason": reason})
            continue
        split = base_split(ep, shard, src.val_fraction, shard.uri)
        buf = buffers.get(domain)
        if buf is None:
            buf = buffers[domain] = _DomainBuffer(domain, ep, {k: int(v.shape[1]) for k, v in obs.items()}, cams,
                                                  keep=src.min_val_episodes)
        elif sorted(obs) != sorted(buf.obs) or sorted(cams) != sorted(buf.images):
            raise RemixError(shard.uri, f"sources[{src.name}].observation",
                             f"domain {domain!r}: episode {ep.episode!r} has keys {sorted(obs)} + cameras {cams}, "
                             f"episode {buf.first!r} has {sorted(buf.obs)} + {buf.images}",
                             "list the observation and images keys to use in the source config")
        buf.add(ep, split, obs, shard.uri)
    if mismatches:
        e = mismatches[0]
        n_bad, n_all = len(mismatches), n_read
        if n_bad == n_all:
            problem = (f"domain_regex {e.regex!r} is a regex that matches nothing: none of the {n_all} episodes "
                       f"match (e.g. value {e.value!r} of episode {e.episode!r})")
        else:
            problem = (f"value {e.value!r} of episode {e.episode!r} does not match domain_regex {e.regex!r} "
                       f"({n_bad} of {n_all} episodes do not match)")
        raise RemixError(shard.uri, f"sources[{src.name}].domain_regex", problem,
                         "fix domain_regex so its first capture group matches every episode's value")

    paths = domain_paths(buffers, shard.uri)
    files: list[PartFile] = []
    try:
        for domain in sorted(buffers):
            buf = buffers.pop(domain)
            rel = f"{INGEST}/{schema.STEPS_DIR}/{paths[domain]}/part-{key}.parquet"
            uri = io.join(out_uri, rel)
            digest = _write_table(uri, buf.table(), [schema.image_col(c) for c in buf.blank])
            s = buf.summary
            files.append(PartFile(
                path=rel, uri=uri, digest=digest, rows=buf.rows, domain=domain, action_dim=buf.action_dim,
                observation=dict(sorted(buf.obs.items())), images=sorted(buf.images), has_task=buf.has_task,
                episodes=s.episodes, train_episodes=s.train_episodes, val_episodes=s.val_episodes,
                train_steps=buf.steps[schema.TRAIN], val_steps=buf.steps[schema.VAL],
                train_candidates=buf.train_candidates, max_val=buf.max_val))
    except BaseException:
        for f in files:
            io.rm(f.uri)
        raise
    return ShardResult(source=src.name, uri=shard.uri, key=key, fingerprint=shard.fingerprint,
                       source_digest=source_digest(src, nan_policy), rows=sum(f.rows for f in files),
                       episodes=sum(f.episodes for f in files), files=files, blank_cameras=sorted(blank),
                       rejected=rejected, source_uri=src.uri)


# --- the whole ingest -----------------------------------------------------------------------


def plan_ingest(cfg: Config, output_uri: str, readers: Mapping[str, SourceReader] | None = None) -> IngestPlan:
    """List every source's shards; a shard whose URI, fingerprint and source config are unchanged
    (and whose files still exist) is kept from the old manifest, the rest are to be read."""
    from remix_core.data.sources import reader_for
    from remix_core.data.sources.guard import guarded

    if not cfg.sources:
        raise RemixError(None, "sources", "no sources configured", "add a [[sources]] table to the config")
    old = load_manifest(output_uri)
    if old is not None and old.get("version") != FORMAT_VERSION:
        old = None
    old_by_key = {s["key"]: s for s in (old or {}).get("shards", [])}
    rdrs = {s.name: guarded(r, s.format) if (r := (readers or {}).get(s.name)) is not None else reader_for(s.format)
            for s in cfg.sources}
    stamp = integrity.load_stamp(output_uri, INGEST) if old is not None else {}
    to_read: list[tuple[SourceConfig, Shard]] = []
    keep: list[ShardResult] = []
    keys: list[str] = []
    for src in cfg.sources:
        digest = source_digest(src, cfg.ingest.nan_policy)
        for shard in rdrs[src.name].list_shards(src):
            key = shard_key(src.name, shard.uri)
            if key in keys:
                raise RemixError(src.uri, f"sources[{src.name}]", f"shard {shard.uri!r} is listed twice",
                                 "the reader must list each shard once")
            keys.append(key)
            rec = old_by_key.get(key)
            if (rec is not None and rec["fingerprint"] == shard.fingerprint and rec["source_digest"] == digest
                    and not _damaged(output_uri, rec, stamp)):
                keep.append(ShardResult.from_dict(rec))
            else:
                to_read.append((src, shard))
    return IngestPlan(to_read, keep, keys, old, rdrs)


def _damaged(output_uri: str, rec: Mapping[str, Any], stamp: Mapping[str, Any]) -> bool:
    """A kept shard's part files are missing or altered (sha256 against the manifest; hashed only
    when size/mtime differ from the stamp, see remix_core.integrity): the shard is read again."""
    bad = integrity.damaged_files(output_uri, {f["path"]: integrity.part_digest(f) for f in rec["files"]}, INGEST, stamp=stamp)
    for path, why in bad.items():
        if why != "missing":
            logging.getLogger("remix.ingest").warning("remix: %s is damaged (%s); re-reading shard %s",
                                                      io.join(output_uri, path), why, rec["uri"])
    return bool(bad)


def _old_paths(old: Mapping[str, Any] | None) -> set[str]:
    return {f["path"] for s in (old or {}).get("shards", []) for f in s["files"]}


def discard_new(output_uri: str, results: Sequence[ShardResult], old: Mapping[str, Any] | None) -> None:
    """Remove files this run wrote that the old manifest does not list (a failed run leaves none)."""
    keep = _old_paths(old)
    for r in results:
        for f in r.files:
            if f.path not in keep:
                io.rm(io.join(output_uri, f.path))


def ingest(cfg: Config, output_uri: str, progress: Progress | None = None,
           readers: Mapping[str, SourceReader] | None = None) -> dict[str, Any]:
    """Ingest every source incrementally; returns the manifest plus `read_shards` (URIs read this run).

    `readers` maps a source name to a reader (default: remix_core.data.sources.reader_for(format)).
    Shards are read in cfg.ingest.workers threads (0: one per core); `progress(done, total, uri)`
    is called after each shard read.
    """
    plan = plan_ingest(cfg, output_uri, readers)
    total = len(plan.to_read)
    workers = min(cfg.ingest.workers or os.cpu_count() or 1, max(total, 1))
    results: list[ShardResult] = []

    def one(item: tuple[SourceConfig, Shard]) -> ShardResult:
        src, shard = item
        return ingest_shard(src, shard, output_uri, nan_policy=cfg.ingest.nan_policy, reader=plan.readers[src.name])

    try:
        if workers <= 1:
            for i, item in enumerate(plan.to_read):
                results.append(one(item))
                if progress:
                    progress(i + 1, total, item[1].uri)
        else:
            with ThreadPoolExecutor(workers, thread_name_prefix="ingest") as ex:
                futs = {ex.submit(one, item): item for item in plan.to_read}
                pending = set(futs)
                while pending:
                    done, pending = wait(pending, return_when=FIRST_EXCEPTION)
                    for f in done:
                        if f.exception() is None:
                            results.append(f.result())
                            if progress:
                                progress(len(results), total, futs[f][1].uri)
                    errs = [f for f in done if f.exception() is not None]
                    if errs:
                        for p in pending:
                            p.cancel()
                        rest, _ = wait(pending)
                        results.extend(p.result() for p in rest if not p.cancelled() and p.exception() is None)
                        raise errs[0].exception()  # type: ignore[misc]
    except BaseException:
        discard_new(output_uri, results, plan.old)
        raise
    order = {shard_key(s.name, sh.uri): i for i, (s, sh) in enumerate(plan.to_read)}
    results.sort(key=lambda r: order[r.key])
    manifest = finalize(cfg, output_uri, results, plan=plan)
    return {**manifest, "read_shards": [r.uri for r in results]}


def _rewrite_split(output_uri: str, pf: PartFile, want: dict[str, str]) -> PartFile:
    """Rewrite one part file's split column so exactly `want` is overridden (absolute, idempotent)."""
    uri = io.join(output_uri, pf.path)
    data = pa.BufferReader(io.read_bytes(uri))
    table = pq.read_table(data)
    repeating = _dictionary_columns(pq.ParquetFile(data).metadata)
    split = table[schema.SPLIT]
    flip = {schema.TRAIN: schema.VAL, schema.VAL: schema.TRAIN}
    target = {ep: flip[s] for ep, s in pf.applied_overrides.items() if ep not in want}  # back to base
    target.update(want)
    for ep, s in target.items():
        mask = pc.equal(table[schema.EPISODE], pa.scalar(ep, pa.string()))
        split = pc.if_else(mask, pa.scalar(s, pa.string()), split)
    table = table.set_column(table.schema.get_field_index(schema.SPLIT), schema.SPLIT, split)
    digest = _write_table(uri, table, repeating)
    return PartFile(**{**asdict(pf), "digest": digest, "applied_overrides": dict(sorted(want.items()))})


def finalize(cfg: Config, output_uri: str, shard_results: Sequence[ShardResult],
             plan: IngestPlan | None = None, readers: Mapping[str, SourceReader] | None = None) -> dict[str, Any]:
    """Merge freshly read shards with the kept ones into the manifest; apply the split rule.

    `shard_results`: the results of `ingest_shard` for the plan's `to_read` shards (kept ones may be
    passed too). With `plan`, a to_read shard without a result is an error; without it, finalize
    lists the shards itself and a shard that appeared or changed after the reads keeps its old
    record (or none) until the next run. Checks across
    shards (action dims and columns per domain, unique safe names, empty and tiny domains), applies
    `split_overrides` by rewriting only the affected part files, writes the manifest atomically,
    then removes the files of vanished or re-read shards that are no longer listed.
    """
    strict = plan is not None
    plan = plan if plan is not None else plan_ingest(cfg, output_uri, readers)
    try:
        return _finalize(cfg, output_uri, list(shard_results), plan, strict)
    except BaseException:
        discard_new(output_uri, shard_results, plan.old)
        raise


def _finalize(cfg: Config, output_uri: str, new: list[ShardResult], plan: IngestPlan, strict: bool) -> dict[str, Any]:
    by_key = {r.key: r for r in plan.keep}
    for r in new:
        by_key[r.key] = r
    missing = [k for k in plan.current_keys if k not in by_key]
    if missing and not strict:
        # The plan was made here, after the shards were read: a shard that appeared or changed since
        # keeps its old record (if any) and is picked up by the next run.
        old = {s["key"]: s for s in (plan.old or {}).get("shards", [])}
        for k in missing:
            if k in old and all(io.exists(io.join(output_uri, f["path"])) for f in old[k]["files"]):
                by_key[k] = ShardResult.from_dict(old[k])
        plan = IngestPlan(plan.to_read, plan.keep, [k for k in plan.current_keys if k in by_key], plan.old,
                          plan.readers)
        missing = []
    if missing:
        wanted = {shard_key(s.name, sh.uri): sh.uri for s, sh in plan.to_read}
        raise RemixError(manifest_uri(output_uri), "shards",
                         f"{len(missing)} shard(s) were not ingested, e.g. {wanted.get(missing[0], missing[0])!r}",
                         "pass finalize the results of ingest_shard for every shard in plan.to_read")
    shards = [by_key[k] for k in plan.current_keys]
    src_by_name = {s.name: s for s in cfg.sources}

    # Per domain: files, and the checks that need every shard.
    files_of: dict[str, list[tuple[ShardResult, PartFile]]] = {}
    for r in shards:
        for f in r.files:
            files_of.setdefault(f.domain, []).append((r, f))
    domain_paths(list(files_of) + [x["domain"] for r in shards for x in r.rejected], manifest_uri(output_uri))
    for d, items in files_of.items():
        r0, f0 = items[0]
        for r, f in items[1:]:
            if f.action_dim != f0.action_dim:
                raise RemixError(r.uri, "action", f"domain {d!r}: action dim {f.action_dim} here, "
                                 f"{f0.action_dim} in {r0.uri}",
                                 "give every episode of a domain the same action layout, or split them into domains")
            if f.observation != f0.observation or f.images != f0.images:
                raise RemixError(r.uri, "observation", f"domain {d!r}: observations {f.observation} + cameras "
                                 f"{f.images} here, {f0.observation} + {f0.images} in {r0.uri}",
                                 "list the same observation and images keys for every source of a domain")
    rejected = [{"source": r.source, "shard": r.uri, **x} for r in shards for x in r.rejected]
    for d in sorted({x["domain"] for x in rejected} - set(files_of)):
        xs = [x for x in rejected if x["domain"] == d]
        raise RemixError(xs[0]["shard"], "action", f"domain {d!r} is empty: all {len(xs)} of its episodes were "
                         f"rejected (e.g. {xs[0]['episode']!r}: {xs[0]['reason']})",
                         "fix the source data, or drop the domain from the config")
    if not files_of:
        raise RemixError(None, "sources", "no episodes were ingested", "check the sources' URIs and keys")

    # The split rule, from summaries only.
    summaries: dict[str, SplitSummary] = {}
    allow: dict[str, bool] = {}
    min_val: dict[str, int] = {}
    origin: dict[str, tuple[str | None, str | None]] = {}
    for d, items in files_of.items():
        s = SplitSummary()
        for _, f in items:
            s = s.merge(f.summary())
        summaries[d] = s
        srcs = [src_by_name[r.source] for r, _ in items if r.source in src_by_name]
        allow[d] = bool(srcs) and all(x.allow_tiny_domains for x in srcs)
        min_val[d] = max((x.min_val_episodes for x in srcs), default=1)
        origin[d] = (items[0][0].source_uri or items[0][0].uri, items[0][0].source)
    split_plan = finalize_splits(summaries, allow, origin, min_val)
    overrides = split_plan.overrides

    # Rewrite only the files whose applied overrides differ from the wanted ones.
    for r in shards:
        for i, f in enumerate(r.files):
            want = {ep: s for ep, s in overrides.items() if f.candidate_steps(ep) is not None}
            if want != f.applied_overrides:
                r.files[i] = _rewrite_split(output_uri, f, want)

    domains: dict[str, Any] = {}
    safe = domain_paths(files_of)
    for d in sorted(files_of):
        items = [(r, f) for r in shards for f in r.files if f.domain == d]
        st = {"train_episodes": 0, "val_episodes": 0, "train_steps": 0, "val_steps": 0}
        for _, f in items:
            st["train_episodes"] += f.train_episodes
            st["val_episodes"] += f.val_episodes
            st["train_steps"] += f.train_steps
            st["val_steps"] += f.val_steps
            for ep, s in f.applied_overrides.items():
                n = f.candidate_steps(ep) or 0
                other = schema.TRAIN if s == schema.VAL else schema.VAL
                st[f"{s}_episodes"] += 1
                st[f"{other}_episodes"] -= 1
                st[f"{s}_steps"] += n
                st[f"{other}_steps"] -= n
        f0 = items[0][1]
        domains[d] = {"path": safe[d], "episodes": sum(f.episodes for _, f in items),
                      "steps": sum(f.rows for _, f in items), "action_dim": f0.action_dim,
                      "observation": f0.observation, "images": f0.images,
                      "has_task": any(f.has_task for _, f in items),
                      "sources": sorted({r.source for r, _ in items}), **st}

    manifest: dict[str, Any] = {
        "version": FORMAT_VERSION,
        "config_digest": cfg.section_digest("sources", "ingest"),
        "rows": sum(r.rows for r in shards),
        "episodes": sum(r.episodes for r in shards),
        "shards": [r.to_dict() for r in shards],
        "domains": domains,
        "rejected": rejected,
        "tiny_domains": sorted(split_plan.tiny_domains),
        "split_overrides": dict(sorted(overrides.items())),
    }
    io.write_json(manifest_uri(output_uri), manifest)
    integrity.record_fingerprints(output_uri, integrity.ingest_files(manifest), INGEST)
    listed = {f.path for r in shards for f in r.files}
    for p in sorted(_old_paths(plan.old) - listed):
        io.rm(io.join(output_uri, p))
    return manifest
