"""Stage `stats`: per-domain statistics of the steps table, the fitted Normalizer and the BinEdges.

`domain_rows` is the part that spreads over the task runner (one domain folder each, a pure
function of its part files); `run` combines them into the one stats table (exactly what
`compute_stats` over all files gives), fits the normalizer and the bins on it, and writes
`stats/stats.parquet`, `normalizer.json`, `bins.json` and `sizes.json`. Every later stage loads
the fitted pair with `load_fitted` and saves it (or its digest) beside its models.
"""

from __future__ import annotations

import posixpath
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import polars as pl

from remix_core.curation.bins import BinEdges
from remix_core.curation.normalize import Normalizer
from remix_core.data import stats as core
from remix_core.runtime import integrity, io
from remix_core.runtime.config import Config
from remix_core.runtime.schema import BINS_FILE, NORMALIZER_FILE, SIZES_FILE, STATS


@dataclass
class StatsResult:
    table: pl.DataFrame
    normalizer: Normalizer
    bins: BinEdges
    sizes: dict[str, Any]
    digests: dict[str, str]  # file -> its recorded digest (xxh3-128:<hex>; blake3:<hex> or sha256 hex before)
    uri: str
    dir: str


def stats_dir(output: str) -> str:
    return io.join(output, STATS)


def load_fitted(output: str) -> tuple[Normalizer, BinEdges]:
    """The normalizer and bin edges every later stage must use (and save beside its models)."""
    d = stats_dir(output)
    return (Normalizer.from_state_dict(io.read_json(io.join(d, NORMALIZER_FILE))),
            BinEdges.from_state_dict(io.read_json(io.join(d, BINS_FILE))))


def domain_parts(files: Mapping[str, str]) -> dict[str, dict[str, str]]:
    """Part files ({path relative to output: digest}) by folder (`domain=<safe>`, one domain each)."""
    return {posixpath.basename(folder): {p: files[p] for p in paths}
            for folder, paths in core.part_groups(list(files)).items()}


def domain_rows(cfg: Config, files: Mapping[str, str]) -> dict[str, Any]:
    """Stats rows and sizes of one domain folder, after checking its part files' digests."""
    integrity.verify_files(cfg.run.output, files, "ingest", "stats")  # never fit on a damaged part file
    uris = sorted(io.join(cfg.run.output, p) for p in files)
    return {"stats": core.domain_stats(uris).to_dict(as_series=False), "sizes": core.domain_sizes(uris)}


def run(cfg: Config, files: Sequence[str], parts: Sequence[Mapping[str, Any]] | None = None) -> StatsResult:
    """The stats table of the steps part files `files` (full URIs), from `domain_rows` results
    `parts` (one per folder) or, when None, computed here; then the normalizer and the bins."""
    out_dir = stats_dir(cfg.run.output)
    if parts is None:
        table = core.compute_stats(list(files))
        sizes = core.domain_sizes(list(files))
    else:
        table = core.combine_stats([pl.DataFrame(p["stats"], schema=core.STATS_SCHEMA) for p in parts],
                                   io.join(cfg.run.output, "ingest"))
        merged = {d: s for p in parts for d, s in p["sizes"].items()}
        sizes = {d: merged[d] for d in sorted(merged)}
    norm = Normalizer.fit(table, cfg.normalization)
    bins = BinEdges.from_config(cfg.bins)
    digests = {
        "stats": core.write_stats(cfg.run.output, table),
        "normalizer": io.write_json(io.join(out_dir, NORMALIZER_FILE), norm.state_dict()),
        "bins": io.write_json(io.join(out_dir, BINS_FILE), bins.state_dict()),
        "sizes": io.write_json(io.join(out_dir, SIZES_FILE), sizes),
    }
    return StatsResult(table, norm, bins, sizes, digests, core.stats_uri(cfg.run.output), out_dir)


def train_sizes(sizes: Mapping[str, Any]) -> dict[str, int]:
    """Train steps per domain of the full data (from sizes.json / the stats result)."""
    return {d: int(s["train_steps"]) for d, s in sizes.items()}
