"""Benchmark: compute_stats against only reading the same columns with Polars.

Generates N steps x D-dim float32 actions across K domains as a steps table (two files per
domain, the ingest layout), then times `compute_stats(files, ["action"])` and
`scan_parquet(files).select([domain, split, action]).collect()` in interleaved pairs (other work
on the machine hits both alike) and reports the median of the per-pair ratios, the load average
before and after, and the per-domain path (`domain_stats` per folder, then `combine_stats`).

    .venv/bin/python bench/bench_stats.py [--steps 10000000] [--dims 7] [--domains 8] [--repeats 7]
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from collections.abc import Callable

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

from remix_core.runtime import schema as S
from remix_core.data.stats import combine_stats, compute_stats, domain_stats, part_groups, steps_files


def make_dataset(root: str, steps: int, dims: int, domains: int, files_per_domain: int = 2, seed: int = 0) -> list[str]:
    """A synthetic steps table: per domain its own action scale, a binary gripper last dim."""
    rng = np.random.default_rng(seed)
    per = steps // domains
    ep_len = 100
    for d in range(domains):
        name = f"domain_{d}"
        scale = 10.0 ** rng.uniform(-2, 2)
        a = (rng.standard_normal((per, dims), dtype=np.float32) * scale).astype(np.float32)
        a[:, -1] = (rng.random(per) < 0.5).astype(np.float32)  # gripper
        episode = np.arange(per) // ep_len
        split = np.where(episode % 10 == 0, S.VAL, S.TRAIN)
        for j, part in enumerate(np.array_split(np.arange(per), files_per_domain)):
            flat = pa.array(a[part].reshape(-1))
            action = pa.FixedSizeListArray.from_arrays(flat, dims).cast(pa.list_(pa.float32()))
            t = pa.table({
                S.DOMAIN: pa.array([name] * len(part)),
                S.EPISODE: pa.array([f"{name}/{e}" for e in episode[part]]),
                S.T: pa.array((part % ep_len).astype(np.int32)),
                S.SPLIT: pa.array(split[part]),
                S.ACTION: action,
            })
            os.makedirs(f"{root}/domain={name}", exist_ok=True)
            pq.write_table(t, f"{root}/domain={name}/part-{j:05d}.parquet")
    return steps_files(root)


def _load() -> str:
    with open("/proc/loadavg") as f:
        return " ".join(f.read().split()[:3])


def _interleaved(fns: dict[str, Callable[[], object]], repeats: int) -> dict[str, list[float]]:
    """Wall times of each function, run in turn `repeats` times."""
    ts: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            ts[k].append(time.perf_counter() - t0)
    return ts


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=10_000_000)
    ap.add_argument("--dims", type=int, default=7)
    ap.add_argument("--domains", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--root", help="generate the table here and reuse it on later runs (default: a temp folder)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = args.root or tmp
        t0 = time.perf_counter()
        if args.root and os.path.isdir(root) and os.listdir(root):
            files = steps_files(root)
            print(f"reusing {len(files)} files under {root}")
        else:
            files = make_dataset(root, args.steps, args.dims, args.domains)
            print(f"generated {args.steps:,} steps x {args.dims} dims, {args.domains} domains, "
                  f"{len(files)} files in {time.perf_counter() - t0:.1f} s")

        def read_only() -> None:
            pl.scan_parquet(files, hive_partitioning=False).select([S.DOMAIN, S.SPLIT, S.ACTION]).collect()

        def stats() -> None:
            compute_stats(files, [S.ACTION])

        groups = list(part_groups(files).values())

        def per_domain() -> None:  # what the flow maps: one domain_stats per folder, run one by one here
            combine_stats([domain_stats(g, [S.ACTION]) for g in groups])

        assert compute_stats(files, [S.ACTION]).equals(combine_stats([domain_stats(g, [S.ACTION]) for g in groups]))
        read_only()  # warm the page cache
        load_before = _load()
        ts = _interleaved({"read": read_only, "stats": stats, "per_domain": per_domain}, args.repeats)
        ratios = [s / r for s, r in zip(ts["stats"], ts["read"], strict=True)]
        med = {k: statistics.median(v) for k, v in ts.items()}
        print(f"polars threads: {pl.thread_pool_size()}, load average before {load_before}, after {_load()}")
        print(f"read only (domain, split, action): {med['read']:.3f} s (median of {args.repeats})")
        print(f"compute_stats(action):             {med['stats']:.3f} s")
        print(f"domain_stats per folder + combine: {med['per_domain']:.3f} s (sequential)")
        print(f"ratio stats / read: median {statistics.median(ratios):.2f}x over {args.repeats} interleaved pairs "
              f"(min {min(ratios):.2f}, max {max(ratios):.2f}; target <= 1.2x, issue 18)")


if __name__ == "__main__":
    main()
