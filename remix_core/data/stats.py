"""Per-domain statistics of the steps table (train split only): Polars reads, one compiled pass aggregates.

One row per (domain, key, dim): count, mean, std (population, ddof=0), min, max, q01, q99 and
`binary` (the dim takes at most two distinct values: a gripper). These feed the per-domain
Normalizer (remix_core.normalize) and so the discretization of the reference policy: Re-Mix
normalizes each domain on its own train split, so units never leak between domains.

The unit of work is one folder of part files (ingest writes one folder per domain): Polars reads
its needed columns once (the train mask is computed in the query), and each list column's Arrow
values buffer is taken in place as a row-major (n, w) view: nothing is copied. One numba kernel
(`stats_kernels._accumulate`, imported on first use) then walks it once, with the mask, and
accumulates every aggregate of every dim:
shifted float64 sums for mean/std, min/max, the first distinct values for `binary`, and the tails
for the quantiles: exact order statistics by selection (a sample places a threshold past each
tail's ranks, the pass gathers only the values beyond it and counts the ties on it, then only
those are partitioned), never a sort. Why numba: one fused pass instead of ~7 numpy passes per
dim plus a transposed copy, and it releases the GIL, so the folders' passes overlap on threads.
The numbers are Polars' own (same dtype rounding, same linear interpolation); folders run on
threads here (`compute_stats`) or as one task each in the flow (`domain_stats` + `combine_stats`).
"""

from __future__ import annotations

import math
import os
import posixpath
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
import polars as pl
import pyarrow as pa

from remix_core.runtime import io
from remix_core.runtime import schema as S
from remix_core.runtime.errors import RemixError
from remix_core.runtime.schema import STATS, STATS_FILE

STATS_COLUMNS = ("domain", "key", "dim", "count", "mean", "std", "min", "max", "q01", "q99", "binary")
STATS_SCHEMA: dict[str, pl.DataType] = {
    "domain": pl.String(),
    "key": pl.String(),
    "dim": pl.Int64(),
    "count": pl.Int64(),
    "mean": pl.Float64(),
    "std": pl.Float64(),
    "min": pl.Float64(),
    "max": pl.Float64(),
    "q01": pl.Float64(),
    "q99": pl.Float64(),
    "binary": pl.Boolean(),
}


# --------------------------------------------------------------------------- reading the table


def steps_files(steps_uri: str) -> list[str]:
    """The Parquet files of a steps table: `<steps_uri>/domain=<safe>/part-*.parquet`."""
    files = io.glob(io.join(steps_uri, "domain=*", "part-*.parquet"))
    if not files:
        raise RemixError(steps_uri, None, "no steps files (domain=*/part-*.parquet) found",
                         "run the ingest stage first, or point at its steps/ folder")
    return files


def steps_root(files: list[str]) -> str:
    """The steps-table URI the files belong to (for error messages)."""
    if not files:
        return "<steps>"
    first = str(files[0])
    cut = first.find("/domain=")
    if cut > 0:
        return first[:cut]
    return posixpath.dirname(first) or first


def _file_schema(uri: str) -> dict[str, pl.DataType]:
    if io.is_local(uri):
        return dict(pl.read_parquet_schema(io.fs_path(uri)[1]))
    import pyarrow.parquet as pq

    fs, path = io.fs_path(uri)
    with fs.open(path, "rb") as f:
        arrow = pq.read_schema(f)
    return dict(pl.from_arrow(arrow.empty_table()).schema)


def table_schema(files: list[str]) -> dict[str, pl.DataType]:
    """Union of the files' columns (domains may carry different observation keys)."""
    return _merge_schemas([_file_schema(f) for f in files])


def _merge_schemas(schemas: list[dict[str, pl.DataType]]) -> dict[str, pl.DataType]:
    """Union of columns; a column that is float32 in one part and float64 in another reads as float64."""
    out: dict[str, pl.DataType] = {}
    for sch in schemas:
        for name, dtype in sch.items():
            prev = out.get(name)
            if prev is None:
                out[name] = dtype
            elif prev != dtype:
                out[name] = pl.List(pl.Float64) if isinstance(prev, pl.List) else pl.Float64
    return out


def scan_steps(files: list[str], columns: list[str], storage_options: dict[str, Any] | None = None,
               schema: dict[str, pl.DataType] | None = None) -> pl.LazyFrame:
    """A lazy frame of `columns` over the files; columns a file lacks read as null.

    Local files (and object-store URIs given `storage_options`) go straight to Polars' native
    reader; other fsspec URIs are read column-projected through pyarrow + fsspec.
    """
    if not files:
        raise RemixError(None, "steps", "no steps files given", "pass the files under <output>/ingest/steps")
    schema = schema if schema is not None else table_schema(files)
    missing = [c for c in columns if c not in schema]
    if missing:
        raise RemixError(steps_root(files), missing[0], "column not in the steps table",
                         f"use one of {sorted(schema)}")
    sub = {c: schema[c] for c in columns}
    local = all(io.is_local(f) for f in files)
    if local or storage_options is not None:
        paths = [io.fs_path(f)[1] for f in files] if local else [str(f) for f in files]
        return pl.scan_parquet(
            paths, schema=sub, missing_columns="insert", extra_columns="ignore", hive_partitioning=False,
            storage_options=None if local else storage_options,
            cast_options=pl.ScanCastOptions(float_cast="upcast"),
        ).select(columns)
    import pyarrow.parquet as pq

    frames = []
    for f in files:
        fs, path = io.fs_path(f)
        with fs.open(path, "rb") as fh:
            pf = pq.ParquetFile(fh)
            have = [c for c in columns if c in pf.schema_arrow.names]
            frames.append(pl.from_arrow(pf.read(columns=have)))
    df = pl.concat(frames, how="diagonal_relaxed")
    for c in columns:
        if c not in df.columns:
            df = df.with_columns(pl.lit(None, dtype=sub[c]).alias(c))
    return df.lazy().select([pl.col(c).cast(sub[c]) for c in columns])


# --------------------------------------------------------------------------- statistics


def _value_keys(schema: dict[str, pl.DataType]) -> list[str]:
    return [S.ACTION] + [S.obs_col(k) for k in S.obs_keys(list(schema))]


def part_groups(files: list[str]) -> dict[str, list[str]]:
    """The files of each folder, by folder (ingest writes one folder `domain=<safe>` per domain):
    the unit of work that `domain_stats` takes, so the stats stage can spread domains over workers."""
    out: dict[str, list[str]] = {}
    for f in sorted(map(str, files)):
        out.setdefault(posixpath.dirname(f) or ".", []).append(f)
    return out


_QUANTILES = (0.01, 0.99)
_BINARY_PREFIX = 4096  # a continuous dim shows a third value within its first rows
_SMALL = 1 << 15  # up to this many values, gather them all and select the order statistics among them
_SAMPLE = 4096  # sample size that places the tail thresholds and the shift of the moment sums

def _quantile_ranks(n: int, q: float) -> tuple[int, float, bool]:
    """Polars' linear quantile (`quantile_idx`): float index (n-1)q, its floor, and whether the
    next order statistic is needed (the index is not whole)."""
    float_idx = (n - 1.0) * q
    idx = min(int(float_idx), n - 1)
    return idx, float_idx, math.ceil(float_idx) != idx


def _threshold(sample: np.ndarray, frac: float, upper: bool) -> float:
    """The sorted sample's value (NaN last) just past a tail holding fraction `frac` of the values:
    ~6 standard deviations of the sample count beyond it, so a miss has probability ~1e-9."""
    s = sample.size
    j = min(s - 1, math.ceil(frac * s + 6.0 * math.sqrt(s * frac * (1.0 - frac)) + 1.0))
    return float(sample[s - 1 - j] if upper else sample[j])


def _train_rows(col: pl.Series, train: np.ndarray, root: str,
                domain: str) -> tuple[list[tuple[np.ndarray, np.ndarray]], int] | None:
    """Each chunk of list column `col` as (rows (n, w), keep (n,) bool): its Arrow values buffer
    taken in place as a row-major view, with the train rows to aggregate (rows with a null list
    skipped), and the number of train vectors; None when the column holds no vector."""
    parts, lo, hi, start = [], None, 0, 0
    for c in col.get_chunks():
        arr = c.to_arrow()
        n = len(arr)
        off = arr.offsets.to_numpy()  # (n + 1,)
        valid = None if arr.null_count == 0 else arr.is_valid().to_numpy(zero_copy_only=False)
        lens = np.diff(off) if valid is None else np.diff(off)[valid]
        if lens.size:
            lo, hi = int(lens.min()) if lo is None else min(lo, int(lens.min())), max(hi, int(lens.max()))
        keep = train[start:start + n] if valid is None else train[start:start + n] & valid
        parts.append((arr, off, valid, keep))
        start += n
    if not hi:
        return None
    if lo != hi:
        lengths = sorted({int(v) for _, off, valid, _ in parts
                          for v in np.unique(np.diff(off) if valid is None else np.diff(off)[valid])})
        raise RemixError(root, col.name, f"domain {domain!r} has {col.name} vectors of different lengths {lengths}",
                         f"every step of a domain needs one {col.name} length; split the domain by robot "
                         "(domain rule / domain_groups) or fix the source")
    w = hi
    dtype = np.float32 if col.dtype.inner == pl.Float32 else np.float64  # as Polars aggregates it
    out, total = [], 0
    for arr, off, valid, keep in parts:
        if arr.values.null_count:
            raise RemixError(root, col.name, f"domain {domain!r} has a null inside a {col.name} vector",
                             "re-run ingest; vectors hold numbers only")
        flat = arr.values.to_numpy(zero_copy_only=True).astype(dtype, copy=False)
        if valid is None:  # every row holds w values, back to back from the first offset
            rows = flat[off[0]:off[0] + (off.size - 1) * w].reshape(-1, w)  # (n, w), a view
        else:  # null lists take no values: gather the kept rows' vectors
            rows = flat[off[:-1][keep][:, None] + np.arange(w)]  # (n_keep, w)
            keep = np.ones(rows.shape[0], bool)
        out.append((rows, keep))
        total += int(np.count_nonzero(keep))
    return out, total


def _key_stats(chunks: list[tuple[np.ndarray, np.ndarray]], n: int) -> list[dict[str, Any]]:
    """count, mean, std (ddof=0), min, max, q01, q99 and binary of each dim of one key, from its
    `n` (> 0) train vectors in `chunks` ((rows (n_c, w), keep (n_c,)) pairs), in one fused pass.

    Reproduces Polars' aggregates in the column's dtype: moments accumulated in float64 (sums
    shifted by a sample mean K, so mean = K + s1/m and m2 = s2 - s1^2/m keep two-pass accuracy)
    and rounded to the dtype; quantiles are exact order statistics (NaN sorted last) interpolated
    linearly in float64 the way Polars does (`linear_interpol`), then rounded. A sorted sample
    sets a threshold just past each tail's ranks; the pass gathers only the values beyond them
    and counts the ties on them, and a tail that misses its ranks (or overflows) falls back to
    a full selection of that dim.
    """
    from remix_core.data.stats_kernels import (_CNT, _EQ_HI, _EQ_LO, _GT, _K, _LT, _MAX, _MIN, _NAN, _ND, _S1,
                                               _S2, _T_HI, _T_LO, _V1, _V2, _accumulate, _sample_rows)

    w = chunks[0][0].shape[1]
    dtype = chunks[0][0].dtype
    cast = dtype.type
    picks = np.sort(np.random.default_rng(0).integers(0, n, _SAMPLE))  # (S,) train indices
    sample = np.empty((_SAMPLE, w), dtype)  # (S, w)
    pos = seen = 0
    for rows, keep in chunks:
        pos, seen = _sample_rows(rows, keep, picks, pos, seen, sample)
    sample.sort(axis=0)  # each dim ascending, NaN last
    finite = np.isfinite(sample)
    used = finite.sum(axis=0)  # (w,)
    shift = np.where(used > 0, np.where(finite, sample, 0).sum(axis=0, dtype=np.float64) / np.maximum(used, 1), 0.0)

    picks_q = [_quantile_ranks(n, q) for q in _QUANTILES]
    ranks = sorted({r for idx, _, nxt in picks_q for r in ((idx, idx + 1) if nxt else (idx,))})
    lo_r = [r for r in ranks if 2 * r < n]
    hi_r = [r for r in ranks if 2 * r >= n]
    ints = np.zeros((7, w), np.int64)
    flts = np.zeros((9, w), np.float64)
    flts[_K] = shift
    flts[_MIN], flts[_MAX] = math.inf, -math.inf
    flts[_V1] = flts[_V2] = math.nan
    if n <= _SMALL:  # gather every value below +inf (+inf itself is counted): any rank is answered
        flts[_T_LO], flts[_T_HI] = math.inf, math.nan
        cap_lo, cap_hi = n, 0
    else:
        for j in range(w):
            col = sample[:, j]
            flts[_T_LO, j] = _threshold(col, (max(lo_r) + 1) / n, False) if lo_r else math.nan
            flts[_T_HI, j] = _threshold(col, (n - min(hi_r)) / n, True) if hi_r else math.nan
        cap_lo = 4 * (max(lo_r) + 1) + 2 * _SAMPLE if lo_r else 0
        cap_hi = 4 * (n - min(hi_r)) + 2 * _SAMPLE if hi_r else 0
    lo_buf = np.empty((w, cap_lo), dtype)  # (w, cap_lo)
    hi_buf = np.empty((w, cap_hi), dtype)  # (w, cap_hi)
    for rows, keep in chunks:
        _accumulate(rows, keep, ints, flts, lo_buf, hi_buf)

    out = []
    for j in range(w):
        m, nan = int(ints[_CNT, j]), int(ints[_NAN, j])
        c_lt, c_eq_lo, c_gt, c_eq_hi = (int(ints[i, j]) for i in (_LT, _EQ_LO, _GT, _EQ_HI))
        t_lo, t_hi = float(flts[_T_LO, j]), float(flts[_T_HI, j])
        order: dict[int, float] = {}
        full = None  # the dim's values, gathered only when a tail misses its ranks
        for r in ranks:
            if r >= m:
                order[r] = math.nan  # NaN sorts last
            elif r < c_lt and c_lt <= cap_lo:
                order[r] = float(np.partition(lo_buf[j, :c_lt], r)[r])
            elif c_lt <= r < c_lt + c_eq_lo:
                order[r] = t_lo
            elif r >= m - c_gt and c_gt <= cap_hi:
                order[r] = float(np.partition(hi_buf[j, :c_gt], r - (m - c_gt))[r - (m - c_gt)])
            elif m - c_gt - c_eq_hi <= r < m - c_gt:
                order[r] = t_hi
            else:  # a miss or an overflow (rare): select among all the dim's values
                if full is None:
                    full = np.concatenate([rows[keep, j] for rows, keep in chunks])  # (n,)
                    full = full[~np.isnan(full)]  # (m,)
                order[r] = float(np.partition(full, r)[r])
        qs = []
        for idx, float_idx, nxt in picks_q:
            lower = order[idx]
            if nxt:
                upper = order[idx + 1]
                if lower != upper:
                    lower = (float_idx - idx) * (upper - lower) + lower
            qs.append(float(cast(lower)))
        if nan or not m:  # a NaN makes the moments NaN, as in Polars
            mean = std = math.nan
        else:
            s1, s2 = float(flts[_S1, j]), float(flts[_S2, j])
            mean = float(cast(float(flts[_K, j]) + s1 / m))
            m2 = s2 - s1 * s1 / m
            std = float(cast(math.sqrt(max(m2, 0.0) / m))) if m2 == m2 else math.nan
        nd = int(ints[_ND, j])
        # np.unique of the first _BINARY_PREFIX values <= 2 (NaN one value), then beyond it no
        # value outside {min, max} (NaN fails): over all values, at most two distinct and no NaN
        binary = nd + (nan > 0) <= 2 if n <= _BINARY_PREFIX else nd <= 2 and not nan
        lo, hi = (float(flts[_MIN, j]), float(flts[_MAX, j])) if m else (math.nan, math.nan)
        out.append({"count": n, "mean": mean, "std": std, "min": lo, "max": hi,
                    "q01": qs[0], "q99": qs[1], "binary": bool(binary)})
    return out


def _domain_frames(df: pl.DataFrame) -> dict[str, pl.DataFrame]:
    """The rows of each domain: the frame itself for one domain (the ingest layout: one folder per
    domain), zero-copy slices when each domain is one contiguous run, else a partition."""
    dom = df[S.DOMAIN]
    if df.height and not dom.null_count() and (dom == dom[0]).all():
        return {dom[0]: df}
    runs = df.select(pl.col(S.DOMAIN).rle()).unnest(S.DOMAIN)
    if runs.height == runs["value"].n_unique():
        out: dict[str, pl.DataFrame] = {}
        start = 0
        for n, d in runs.iter_rows():
            out[d] = df.slice(start, n)
            start += n
        return out
    return {k[0]: v for k, v in df.partition_by(S.DOMAIN, as_dict=True, maintain_order=True).items()}


def _one_domain(files: list[str]) -> str | None:
    """The domain of every row of local `files` when their Parquet statistics prove it (in every
    row group the domain column's min equals its max, no nulls), so the column need not be decoded
    (that is a third of the read); None when they do not."""
    import pyarrow.parquet as pq

    value = None
    for f in files:
        if not io.is_local(f):
            return None
        md = pq.read_metadata(io.fs_path(f)[1])
        for i in range(md.num_row_groups):
            rg = md.row_group(i)
            col = next((rg.column(j) for j in range(rg.num_columns) if rg.column(j).path_in_schema == S.DOMAIN), None)
            st = col.statistics if col is not None else None
            if st is None or not st.has_min_max or not st.has_null_count or st.null_count or st.min != st.max:
                return None
            if value not in (None, st.min):
                return None
            value = st.min
    return value if isinstance(value, str) else None


def _group_stats(files: list[str], keys: list[str], schema: dict[str, pl.DataType],
                 storage_options: dict[str, Any] | None) -> tuple[pl.DataFrame, list[str]]:
    """Stats rows of the domains in `files` for the `keys` they have, and the domains without train rows."""
    root = steps_root(files)
    present = [k for k in keys if k in schema]
    one = _one_domain(files)
    # the train mask is computed inside the query (on Polars' threads, while it decodes), as
    # uint8 so that it comes out as a plain numpy array
    is_train = (pl.col(S.SPLIT) == S.TRAIN).fill_null(False).cast(pl.UInt8).alias(S.SPLIT)
    if one is not None:
        frames = {one: scan_steps(files, [S.SPLIT, *present], storage_options, schema).with_columns(is_train).collect()}
    else:
        frames = _domain_frames(scan_steps(files, [S.DOMAIN, S.SPLIT, *present], storage_options, schema)
                                .with_columns(is_train).collect())
    cols: dict[str, list[Any]] = {c: [] for c in STATS_COLUMNS}
    empty: list[str] = []
    for d, frame in sorted(frames.items()):
        train = frame[S.SPLIT].to_numpy(writable=True).view(np.bool_)  # (n,)
        if not train.any():
            empty.append(d)
            continue
        has_action = False
        for k in present:
            got = _train_rows(frame[k], train, root, d)
            if got is None:
                continue
            has_action |= k == S.ACTION
            chunks, n = got
            if not n:
                continue
            for i, r in enumerate(_key_stats(chunks, n)):
                cols["domain"].append(d)
                cols["key"].append(k)
                cols["dim"].append(i)
                for name, v in r.items():
                    cols[name].append(v)
        if S.ACTION in keys and not has_action:
            raise RemixError(root, S.ACTION, f"domain {d!r} has no action values",
                             "re-run ingest; every step needs an action")
    return pl.DataFrame(cols, schema=STATS_SCHEMA), empty


def _no_train_error(root: str, empty: list[str]) -> RemixError:
    return RemixError(root, S.SPLIT, f"domain {empty[0]!r} has no train rows"
                      + (f" (also: {', '.join(map(repr, empty[1:]))})" if len(empty) > 1 else ""),
                      "give the domain train episodes (lower val_fraction) or drop it from the sources")


def _resolve_keys(keys: list[str] | None, schema: dict[str, pl.DataType], root: str) -> list[str]:
    if keys is None:
        return _value_keys(schema)
    keys = [k if k in schema or S.obs_col(k) not in schema else S.obs_col(k) for k in keys]
    missing = [k for k in keys if k not in schema]
    if missing:
        raise RemixError(root, missing[0], "column not in the steps table", f"use one of {sorted(schema)}")
    return keys


def domain_stats(files: list[str], keys: list[str] | None = None,
                 storage_options: dict[str, Any] | None = None) -> pl.DataFrame:
    """The stats rows of the domain(s) whose part files are `files` (one `part_groups` entry):
    what one worker computes; `combine_stats` of every group's rows is `compute_stats` (which reads
    each folder with the whole table's dtypes: the same wherever a column has one dtype, as ingest
    writes float32 everywhere)."""
    if not files:
        raise RemixError(None, "steps", "no steps files given", "pass the files under <output>/ingest/steps")
    root = steps_root(files)
    schema = table_schema(files)
    table, empty = _group_stats(files, _resolve_keys(keys, schema, root), schema, storage_options)
    if empty:
        raise _no_train_error(root, empty)
    return table


def combine_stats(tables: list[pl.DataFrame], where: str | None = None) -> pl.DataFrame:
    """One stats table from per-group tables, ordered by domain (key and dim order kept within
    a domain); a domain found in two groups is an error, its numbers would be split."""
    seen: set[str] = set()
    for t in tables:
        for d in t["domain"].unique().to_list():
            if d in seen:
                raise RemixError(where, "domain", f"domain {d!r} has part files in two folders",
                                 "keep each domain's part files in one folder (the ingest layout domain=<name>/)")
            seen.add(d)
    if not tables:
        return pl.DataFrame(schema=STATS_SCHEMA)
    return pl.concat(tables).sort("domain", maintain_order=True)


def compute_stats(files: list[str], keys: list[str] | None = None,
                  storage_options: dict[str, Any] | None = None, workers: int | None = None) -> pl.DataFrame:
    """Per-domain, per-key, per-dim statistics of the train split.

    keys: column names ("action", "observation.<k>"); None: action and every observation column.
    Quantiles use linear interpolation (numpy's default, Polars' "linear"). Raises RemixError when a
    domain has no train rows, when a key's width differs inside one domain, or when a domain's part
    files lie in two folders.

    Why this shape: each folder of part files (one domain) is read once with Polars and its list
    columns are taken in place as (n, w) views of their Arrow buffers; moments, min/max, `binary`
    and the tails of exact quantiles (selection, not a sort) come from one compiled pass that
    releases the GIL, so folders run on `workers` threads (default: one per core). The same
    `domain_stats` per folder is what the flow maps.
    """
    if not files:
        raise RemixError(None, "steps", "no steps files given", "pass the files under <output>/ingest/steps")
    root = steps_root(files)
    groups = part_groups(files)
    schema = table_schema(files)  # every folder reads with the table's dtypes, as one table would
    keys = _resolve_keys(keys, schema, root)
    workers = max(1, min(len(groups), workers or os.cpu_count() or 1))

    def one(g: str) -> tuple[pl.DataFrame, list[str]]:
        return _group_stats(groups[g], keys, schema, storage_options)

    if workers == 1:
        results = [one(g) for g in groups]
    else:
        with ThreadPoolExecutor(workers) as pool:
            results = list(pool.map(one, groups))
    empty = sorted(d for _, e in results for d in e)
    if empty:
        raise _no_train_error(root, empty)
    return combine_stats([t for t, _ in results], root)


def domain_sizes(files: list[str], storage_options: dict[str, Any] | None = None) -> dict[str, dict[str, int]]:
    """Per domain: train_steps, val_steps, train_episodes, val_episodes."""
    lf = scan_steps(files, [S.DOMAIN, S.SPLIT, S.EPISODE], storage_options)
    g = lf.group_by(S.DOMAIN, S.SPLIT).agg(pl.len().alias("steps"), pl.col(S.EPISODE).n_unique().alias("episodes")).collect()
    out: dict[str, dict[str, int]] = {}
    for d, split, steps, eps in g.sort(S.DOMAIN, S.SPLIT).iter_rows():
        if split not in S.SPLITS:
            raise RemixError(steps_root(files), S.SPLIT, f"domain {d!r} has split value {split!r}",
                             f"split must be one of {list(S.SPLITS)}; re-run ingest")
        e = out.setdefault(d, {f"{s}_{w}": 0 for s in S.SPLITS for w in ("steps", "episodes")})
        e[f"{split}_steps"] = int(steps)
        e[f"{split}_episodes"] = int(eps)
    return out


# --------------------------------------------------------------------------- persistence


def stats_uri(output: str) -> str:
    return io.join(output, STATS, STATS_FILE)


def write_stats(output: str, stats: pl.DataFrame) -> str:
    """Atomically write the stats table to `<output>/stats/stats.parquet`; returns its sha256."""
    check_stats(stats, stats_uri(output))
    table: pa.Table = stats.select(list(STATS_COLUMNS)).sort("domain", "key", "dim").to_arrow()
    return io.write_parquet(stats_uri(output), table)


def read_stats(output: str) -> pl.DataFrame:
    """The stats table of a run (`<output>/stats/stats.parquet`)."""
    uri = stats_uri(output)
    if not io.exists(uri):
        raise RemixError(uri, None, "stats table not found", "run the stats stage first")
    df = pl.from_arrow(io.read_parquet(uri))
    check_stats(df, uri)
    return df.select([pl.col(c).cast(t) for c, t in STATS_SCHEMA.items()])




def check_stats(stats: pl.DataFrame, where: str | None = None) -> None:
    """The stats table has every column; raises RemixError naming the first missing one."""
    missing = [c for c in STATS_COLUMNS if c not in stats.columns]
    if missing:
        raise RemixError(where, missing[0], "stats table lacks this column", "recompute with remix_core.stats.compute_stats")
