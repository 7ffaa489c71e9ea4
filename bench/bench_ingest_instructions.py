"""User-space instructions a shard of the ingest and of the raw read, counted by valgrind's
callgrind (load-independent, unlike CPU time on a shared machine): each is run in its own process
over 2 and over 6 copies of the Bridge shard, after a 1-shard warm-up, and (I6 - I2) / 4 is the
figure a shard (imports and one-time costs cancel). Needs valgrind; ~2 minutes a process.

    .venv/bin/python bench/bench_ingest_instructions.py [--root CHECKOUT]

--root: the checkout whose ingest is counted (default this one), e.g. a `git archive` of a base commit.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = r'''
import shutil, sys, tempfile
from pathlib import Path
root, what, n, data = sys.argv[1], sys.argv[2], int(sys.argv[3]), Path(sys.argv[4])
sys.path.insert(0, root)
from bench import bench_ingest as b
warm, src = data / "1" / "bridge_dataset" / "1.0.0", data / str(n) / "bridge_dataset" / "1.0.0"
if what == "raw":
    b._raw_read(warm)
    b._raw_read(src)
else:
    out = Path(tempfile.mkdtemp()) / "o"
    b._ingest_once(warm, out)
    b._ingest_once(src, out)
'''


def count(root: str, what: str, n: int, data: Path) -> int:
    with tempfile.TemporaryDirectory() as tmp:
        p = subprocess.run(["valgrind", "--tool=callgrind", f"--callgrind-out-file={tmp}/cg.out", sys.executable,
                            "-c", CHILD, root, what, str(n), str(data)], capture_output=True, text=True, check=True)
    m = re.search(r"Collected : (\d+)", p.stderr)
    if m is None:
        raise RuntimeError(f"no instruction count in valgrind's output: {p.stderr[-500:]}")
    return int(m.group(1))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--root", default=str(ROOT))
    a = ap.parse_args()
    sys.path.insert(0, str(ROOT))
    from bench.bench_ingest import make_dataset

    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp)
        for n in (1, 2, 6):
            make_dataset(data / str(n), n)
        for what in ("raw", "ingest"):
            i2, i6 = count(a.root, what, 2, data), count(a.root, what, 6, data)
            print(f"{what:6s} {(i6 - i2) / 4 / 1e6:6.1f} M instructions a shard  (2 shards {i2:,}, 6 shards {i6:,})")


if __name__ == "__main__":
    main()
