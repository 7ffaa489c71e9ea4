"""Ingestion throughput and memory: the Bridge shard replicated to >= 200 MB, the whole `ingest`
(parse + checks + Parquet write, one worker) side by side with the raw read of the same bytes
(the `tfrecord` package decoding every record into numpy, the usual TensorFlow-free reader), and
peak memory as the number of shards grows.

    .venv/bin/python bench/bench_ingest.py [--mb 200] [--runs 3] [--breakdown]

--breakdown adds CPU ms per shard per step of the ingest (wrappers around the step functions,
median of --runs further ingests; the wrappers add ~0.1 ms per shard).
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SRC = ROOT / ".." / "shared" / "data" / "bridge_debug" / "1.0.0"
SHARD = "bridge_dataset-train.tfrecord-00000-of-00001"


def make_dataset(dst: Path, copies: int) -> Path:
    """A TFDS dir whose train split has `copies` shards (copies of the Bridge train shard)."""
    d = dst / "bridge_dataset" / "1.0.0"
    d.mkdir(parents=True, exist_ok=True)
    shutil.copy(SRC / "features.json", d / "features.json")
    info = json.loads((SRC / "dataset_info.json").read_text())
    info["splits"] = [{"name": "train", "filepathTemplate": "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}",
                       "shardLengths": ["25"] * copies}]
    (d / "dataset_info.json").write_text(json.dumps(info))
    for i in range(copies):
        shutil.copy(SRC / SHARD, d / f"bridge_dataset-train.tfrecord-{i:05d}-of-{copies:05d}")
    return d


def config(uri: Path, out: Path) -> dict:
    return {"run": {"output": str(out)},
            "sources": [{"name": "bridge", "format": "rlds", "uri": str(uri), "observation": ["state"],
                         "images": ["image_0", "image_1", "image_2", "image_3"]}],
            "ingest": {"workers": 1}}


def raw_read(d: Path) -> tuple[float, int]:
    """The `tfrecord` package reading every record into numpy (no index file, no TensorFlow)."""
    return _raw_read(d)[::2]


def _raw_read(d: Path) -> tuple[float, float, int]:
    """(wall s, CPU s, records) of the raw read."""
    from tfrecord.reader import tfrecord_loader

    t0, c0 = time.perf_counter(), time.process_time()
    n = 0
    for f in sorted(d.glob("*.tfrecord-*")):
        for _rec in tfrecord_loader(str(f), None):
            n += 1
    return time.perf_counter() - t0, time.process_time() - c0, n


def ingest_once(d: Path, out: Path) -> tuple[float, int]:
    return _ingest_once(d, out)[::2]


def _ingest_once(d: Path, out: Path) -> tuple[float, float, int]:
    """(wall s, CPU s, episodes) of one whole ingest into a fresh `out`."""
    from remix_core.runtime.config import parse_config
    from remix_core.data.ingest import ingest

    shutil.rmtree(out, ignore_errors=True)
    t0, c0 = time.perf_counter(), time.process_time()
    m = ingest(parse_config(config(d, out)), str(out))
    return time.perf_counter() - t0, time.process_time() - c0, m["episodes"]


def _loadavg() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "n/a"


def peak_rss_child(d: Path) -> float:
    code = (f"import sys, resource; sys.path.insert(0, {str(ROOT)!r}); "
            f"from bench.bench_ingest import ingest_once; from pathlib import Path; import tempfile; "
            f"ingest_once(Path({str(d)!r}), Path(tempfile.mkdtemp()) / 'o'); "
            f"print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(p.stdout.strip().splitlines()[-1])


def breakdown(d: Path, out: Path, runs: int) -> dict[str, float]:
    """CPU ms per shard of each step of `ingest` (median over `runs` ingests into a fresh `out`)."""
    import collections
    import functools

    from remix_core.data import ingest as ing
    from remix_core.data.sources import rlds
    from remix_core.runtime import io as rio

    acc: collections.Counter[str] = collections.Counter()
    pt = time.process_time

    def timed(owner, name: str, key: str) -> None:
        f = getattr(owner, name)

        @functools.wraps(f)
        def g(*a, **k):
            t = pt()
            try:
                return f(*a, **k)
            finally:
                acc[key] += pt() - t
        setattr(owner, name, g)

    def timed_iter(owner, name: str, key: str) -> None:
        f = getattr(owner, name)

        def g(*a, **k):
            it = f(*a, **k)
            while True:
                t = pt()
                try:
                    x = next(it)
                except StopIteration:
                    acc[key] += pt() - t
                    return
                acc[key] += pt() - t
                yield x
        setattr(owner, name, g)

    hashing = getattr(rio, "_HashingWriter", None)  # absent before the streaming write: no split

    class Writer(hashing or object):  # type: ignore[misc]
        def write(self, b: bytes) -> int:
            t = pt()
            self.hasher.update(b)
            t1 = pt()
            self._f.write(b)
            acc["digest of the part file"] += t1 - t
            acc["file write"] += pt() - t1
            self._n += len(b)
            return len(b)

    saved = (rlds.iter_records, rlds.RldsReader._episode, ing._check_episode, ing._DomainBuffer.add,
             ing._DomainBuffer.table, rio.write_parquet, ing.ingest_shard)
    timed_iter(rlds, "iter_records", "record read + CRC32C")
    timed(rlds.RldsReader, "_episode", "reader (parse, blank check)")
    timed(ing, "_check_episode", "checks")
    timed(ing._DomainBuffer, "add", "episode buffer")
    timed(ing._DomainBuffer, "table", "column join")
    timed(rio, "write_parquet", "part file (encode+hash+write+rename)")
    timed(ing, "ingest_shard", "ingest_shard (all of a shard)")
    if hashing is not None:
        rio._HashingWriter = Writer
    try:
        per_run = []
        for _ in range(runs):
            acc.clear()
            shutil.rmtree(out, ignore_errors=True)
            t = pt()
            _ingest_once(d, out)
            acc["whole ingest (+ plan, finalize)"] = pt() - t
            per_run.append(dict(acc))
    finally:
        (rlds.iter_records, rlds.RldsReader._episode, ing._check_episode, ing._DomainBuffer.add,
         ing._DomainBuffer.table, rio.write_parquet, ing.ingest_shard) = saved
        if hashing is not None:
            rio._HashingWriter = hashing
    shards = len(list(d.glob("*.tfrecord-*")))
    return {k: statistics.median(r.get(k, 0.0) for r in per_run) * 1e3 / shards for k in per_run[0]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--mb", type=float, default=200)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--breakdown", action="store_true", help="CPU ms per shard per step")
    a = ap.parse_args()
    shard_mb = (SRC / SHARD).stat().st_size / 1e6
    copies = max(1, int(a.mb / shard_mb + 0.999))
    tmp = Path(tempfile.mkdtemp(prefix="remix-bench-ingest-"))
    d = make_dataset(tmp / "src", copies)
    mb = copies * shard_mb
    load0 = _loadavg()
    raw_t, ing_t, raw_c, ing_c = [], [], [], []
    _raw_read(d)  # warm-up: the page cache, and one-time imports (pandas by pyarrow, PIL) in neither figure
    _ingest_once(d, tmp / "out")
    for _ in range(a.runs):  # interleaved: both see the same machine noise
        t, c, _n = _raw_read(d)
        raw_t.append(t)
        raw_c.append(c)
        t, c, eps = _ingest_once(d, tmp / "out")
        ing_t.append(t)
        ing_c.append(c)
    r, i = statistics.median(raw_t), statistics.median(ing_t)
    pairs = statistics.median(x / y for x, y in zip(raw_t, ing_t))
    cpu = statistics.median(raw_c) / statistics.median(ing_c)
    cpu_pairs = statistics.median(x / y for x, y in zip(raw_c, ing_c))
    print(f"data: {copies} shards, {mb:.0f} MB, {eps} episodes, 4 cameras + state")
    print(f"raw read (tfrecord package -> numpy): {mb / r:7.1f} MB/s  {eps / r:8.0f} episodes/s  (median of {a.runs})")
    print(f"remix ingest (1 worker, to Parquet):  {mb / i:7.1f} MB/s  {eps / i:8.0f} episodes/s  (median of {a.runs})")
    print(f"ingest / raw read speed: {r / i:.2f}")
    print(f"  exact: {r / i:.3f} (wall medians), {pairs:.3f} (median of per-run pairs), {cpu:.3f} (CPU-time medians), "
          f"{cpu_pairs:.3f} (CPU time, median of pairs)")
    print(f"  CPU ms per shard: raw read {statistics.median(raw_c) * 1e3 / copies:.2f}, "
          f"ingest {statistics.median(ing_c) * 1e3 / copies:.2f}")
    print(f"  load average: {load0} before, {_loadavg()} after")
    if a.breakdown:
        n_raw = statistics.median(raw_c) * 1e3 / copies
        print(f"CPU ms per {shard_mb:.2f} MB shard (median of {a.runs}; raw read {n_raw:.2f}):")
        for k, v in breakdown(d, tmp / "out", a.runs).items():
            print(f"  {k:40s} {v:6.2f}")
    small = make_dataset(tmp / "small", max(1, copies // 6))
    print(f"peak RSS: {max(1, copies // 6)} shards {peak_rss_child(small):.0f} MB, {copies} shards {peak_rss_child(d):.0f} MB")
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
