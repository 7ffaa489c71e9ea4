import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from remix_core.runtime import schema as S
from remix_core.runtime.errors import RemixError
from remix_core.data.stats import (STATS_COLUMNS, combine_stats, compute_stats, domain_sizes, domain_stats,
                                   part_groups, read_stats, steps_files, write_stats)


def write_domain(root, domain, actions, splits, obs=None, episodes=None, part=0):
    """One part file of the steps-table layout: <root>/domain=<safe>/part-NNNNN.parquet."""
    n = len(actions)
    episodes = episodes or [f"{domain}/{i // 2}" for i in range(n)]
    cols = {
        S.DOMAIN: pa.array([domain] * n),
        S.EPISODE: pa.array(episodes),
        S.T: pa.array(np.arange(n, dtype=np.int32)),
        S.SPLIT: pa.array(splits),
        S.ACTION: pa.array([list(map(float, a)) for a in actions], pa.list_(pa.float32())),
        S.IS_FIRST: pa.array([i == 0 for i in range(n)]),
        S.IS_LAST: pa.array([i == n - 1 for i in range(n)]),
        S.REWARD: pa.array(np.zeros(n, dtype=np.float32)),
    }
    for k, v in (obs or {}).items():
        cols[S.obs_col(k)] = pa.array([list(map(float, r)) for r in v], pa.list_(pa.float32()))
    d = root / f"domain={S.safe_name(domain)}"
    d.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(cols), d / f"part-{part:05d}.parquet")


def row(stats, domain, key, dim):
    r = stats.filter((pl.col("domain") == domain) & (pl.col("key") == key) & (pl.col("dim") == dim))
    assert r.height == 1
    return r.row(0, named=True)


@pytest.fixture
def table(tmp_path):
    # domain a: dim0 = 1..10 (train) + a val outlier, dim1 = gripper {0,1}, dim2 constant 3.5
    a_train = [[float(i), float(i % 2), 3.5] for i in range(1, 11)]
    a_val = [[1000.0, 1.0, 3.5]]
    write_domain(tmp_path, "a", a_train + a_val, ["train"] * 10 + ["val"],
                 obs={"state": [[i * 2.0] for i in range(11)]})
    # domain "b/x" (unsafe name): 2-dim actions, in two files, no observation.state column
    write_domain(tmp_path, "b/x", [[-1.0, 0.0], [1.0, 10.0]], ["train", "train"], part=0)
    write_domain(tmp_path, "b/x", [[3.0, 20.0], [5.0, 5.0]], ["train", "val"], part=1,
                 episodes=["b/x/9", "b/x/9"])
    return tmp_path


def test_worked_numbers(table):
    files = steps_files(str(table))
    st = compute_stats(files)
    assert tuple(st.columns) == STATS_COLUMNS
    x = np.arange(1, 11, dtype=np.float64)
    r = row(st, "a", "action", 0)
    assert r["count"] == 10  # the val row (1000) is excluded
    assert r["mean"] == pytest.approx(5.5)
    assert r["std"] == pytest.approx(np.std(x))  # population: sqrt(8.25)
    assert r["std"] == pytest.approx(2.8722813, rel=1e-6)
    assert (r["min"], r["max"]) == (1.0, 10.0)
    assert r["q01"] == pytest.approx(np.quantile(x, 0.01)) and r["q01"] == pytest.approx(1.09)
    assert r["q99"] == pytest.approx(np.quantile(x, 0.99)) and r["q99"] == pytest.approx(9.91)
    assert r["binary"] is False
    g = row(st, "a", "action", 1)
    assert g["binary"] is True and g["mean"] == pytest.approx(0.5) and g["std"] == pytest.approx(0.5)
    c = row(st, "a", "action", 2)
    assert c["std"] == 0.0 and c["mean"] == pytest.approx(3.5) and np.isfinite(c["q99"])
    s = row(st, "a", "observation.state", 0)
    assert s["mean"] == pytest.approx(9.0) and s["count"] == 10
    # domain b/x: 3 train rows over two files, width 2, no observation.state rows
    b0 = row(st, "b/x", "action", 0)
    assert b0["count"] == 3 and b0["mean"] == pytest.approx(1.0) and b0["std"] == pytest.approx(np.std([-1, 1, 3]))
    b1 = row(st, "b/x", "action", 1)
    assert b1["max"] == 20.0 and b1["binary"] is False
    assert st.filter(pl.col("domain") == "b/x").height == 2
    assert sorted(st["domain"].unique().to_list()) == ["a", "b/x"]


def test_keys_and_binary_beyond_prefix(tmp_path):
    rng = np.random.default_rng(0)
    n = 10_000  # more rows than the binary prefix check
    grip = np.zeros(n)
    grip[::2] = 1.0
    grip[-1] = 0.5  # a third value only at the very end: not binary
    acts = np.stack([rng.standard_normal(n), grip, (rng.random(n) < 0.3).astype(float)], axis=1)
    write_domain(tmp_path, "d", acts.tolist(), ["train"] * n)
    st = compute_stats(steps_files(str(tmp_path)), [S.ACTION])
    assert [row(st, "d", "action", i)["binary"] for i in range(3)] == [False, False, True]
    a32 = acts.astype(np.float32).astype(np.float64)
    r = row(st, "d", "action", 0)
    assert r["mean"] == pytest.approx(a32[:, 0].mean(), abs=1e-6)
    assert r["std"] == pytest.approx(a32[:, 0].std(), rel=1e-6)
    assert r["q01"] == pytest.approx(np.quantile(a32[:, 0], 0.01), rel=1e-6)
    assert r["q99"] == pytest.approx(np.quantile(a32[:, 0], 0.99), rel=1e-6)
    with pytest.raises(RemixError, match="observation.nope"):
        compute_stats(steps_files(str(tmp_path)), ["observation.nope"])


def test_ragged_action_in_one_domain_is_an_error(tmp_path):
    write_domain(tmp_path, "mixed", [[1.0, 2.0], [1.0, 2.0, 3.0]], ["train", "train"])
    with pytest.raises(RemixError) as e:
        compute_stats(steps_files(str(tmp_path)))
    msg = str(e.value)
    assert e.value.field == "action" and "mixed" in msg and "[2, 3]" in msg and "fix:" in msg
    assert e.value.file == str(tmp_path)


def test_domain_without_train_rows_is_an_error(tmp_path):
    write_domain(tmp_path, "ok", [[1.0]], ["train"])
    write_domain(tmp_path, "valonly", [[1.0], [2.0]], ["val", "val"])
    with pytest.raises(RemixError, match="valonly"):
        compute_stats(steps_files(str(tmp_path)))


def test_domains_not_contiguous_in_file_order(tmp_path):
    # rows of two domains interleaved inside one file still give per-domain numbers
    d = tmp_path / "domain=x"
    d.mkdir()
    pq.write_table(pa.table({
        S.DOMAIN: ["x", "y", "x", "y"], S.SPLIT: ["train"] * 4, S.EPISODE: ["e1", "e2", "e1", "e2"],
        S.ACTION: pa.array([[1.0], [10.0], [3.0], [30.0]], pa.list_(pa.float32())),
    }), d / "part-00000.parquet")
    st = compute_stats(steps_files(str(tmp_path)))
    assert row(st, "x", "action", 0)["mean"] == pytest.approx(2.0)
    assert row(st, "y", "action", 0)["mean"] == pytest.approx(20.0)


def test_domain_sizes(table):
    sizes = domain_sizes(steps_files(str(table)))
    assert sizes["a"] == {"train_steps": 10, "val_steps": 1, "train_episodes": 5, "val_episodes": 1}
    assert sizes["b/x"] == {"train_steps": 3, "val_steps": 1, "train_episodes": 2, "val_episodes": 1}


def test_write_read_round_trip(table, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("run"))
    st = compute_stats(steps_files(str(table)))
    digest = write_stats(out, st)
    assert len(digest) == 64
    back = read_stats(out)
    assert back.equals(st.sort("domain", "key", "dim"))
    with pytest.raises(RemixError, match="not found"):
        read_stats(out + "/elsewhere")


def test_no_files_is_an_error(tmp_path):
    with pytest.raises(RemixError, match="no steps files"):
        steps_files(str(tmp_path))


def test_any_fsspec_uri(table):
    # a non-local store (fsspec memory://) goes through the pyarrow + fsspec reader: same numbers
    import fsspec

    mem = fsspec.filesystem("memory")
    local = steps_files(str(table))
    for f in local:
        rel = f[len(str(table)):]
        mem.pipe(f"/steps-test{rel}", open(f, "rb").read())
    files = steps_files("memory://steps-test")
    assert len(files) == len(local) and all(f.startswith("memory://") for f in files)
    assert compute_stats(files).equals(compute_stats(local))
    assert domain_sizes(files) == domain_sizes(local)
    mem.rm("/steps-test", recursive=True)


def test_quantiles_by_selection_are_polars_exact(tmp_path):
    # more values than _SMALL: the order statistics come from the sampled tail thresholds
    rng = np.random.default_rng(3)
    n = 120_000
    acts = np.stack([
        rng.standard_normal(n) * 50 + 7,                               # continuous
        (rng.random(n) < 0.3).astype(float),                          # gripper: both quantiles on a tie
        np.where(rng.random(n) < 0.985, 0.0, rng.standard_normal(n)),  # both quantiles on the tie at 0
        rng.choice([0.0, 1.0, 2.0], n, p=[0.9, 0.085, 0.015]) + rng.random(n) * (rng.random(n) < 0.015),  # q99 past a tie
        rng.integers(-3, 4, n).astype(float),                         # a few repeated values
        np.where(rng.random(n) < 0.05, np.nan, rng.standard_normal(n)),  # NaN sorts last (no selection threshold)
    ], axis=1).astype(np.float32)
    write_domain(tmp_path, "big", acts.tolist(), ["train"] * n)
    st = compute_stats(steps_files(str(tmp_path)), [S.ACTION])
    for i in range(acts.shape[1]):
        x = pl.Series(acts[:, i])
        r = row(st, "big", "action", i)
        q01, q99 = x.quantile(0.01, interpolation="linear"), x.quantile(0.99, interpolation="linear")
        assert r["q01"] == q01  # the same float, not just close
        assert r["q99"] == q99 or (np.isnan(r["q99"]) and np.isnan(q99))
        assert (r["min"], r["max"]) == (x.min(), x.max())
        assert r["mean"] == pytest.approx(x.mean(), rel=1e-6, nan_ok=True)
        assert r["std"] == pytest.approx(x.std(ddof=0), rel=1e-6, nan_ok=True)
    # worked: the linear interpolation between the order statistics at (n-1)q
    s = np.sort(acts[:, 0].astype(np.float64))
    f = (n - 1) * 0.99
    k = int(f)
    assert row(st, "big", "action", 0)["q99"] == float(np.float32(s[k] + (f - k) * (s[k + 1] - s[k])))
    assert [row(st, "big", "action", i)["binary"] for i in range(6)] == [False, True, False, False, False, False]
    assert np.isnan(row(st, "big", "action", 5)["q99"]) and row(st, "big", "action", 5)["count"] == n


def test_per_domain_path_gives_the_whole_table(table):
    # what the flow maps: one domain_stats per folder, then combine_stats
    files = steps_files(str(table))
    groups = part_groups(files)
    assert [g.rsplit("/", 1)[-1] for g in groups] == ["domain=a", f"domain={S.safe_name('b/x')}"]
    assert len(groups[str(table / f"domain={S.safe_name('b/x')}")]) == 2
    parts = [domain_stats(fs) for fs in reversed(list(groups.values()))]  # any order of arrival
    assert combine_stats(parts).equals(compute_stats(files))
    assert combine_stats(parts).equals(compute_stats(files, workers=1))
    assert domain_stats(groups[str(table / "domain=a")])["domain"].unique().to_list() == ["a"]


def test_a_domain_in_two_folders_is_an_error(tmp_path):
    write_domain(tmp_path, "x", [[1.0], [2.0]], ["train", "train"])
    d = tmp_path / "domain=y"
    d.mkdir()
    pq.write_table(pa.table({S.DOMAIN: ["x"], S.SPLIT: ["train"], S.EPISODE: ["e"],
                             S.ACTION: pa.array([[3.0]], pa.list_(pa.float32()))}), d / "part-00000.parquet")
    with pytest.raises(RemixError, match="domain 'x' has part files in two folders"):
        compute_stats(steps_files(str(tmp_path)))


def test_null_vectors_are_skipped(tmp_path):
    # a key some rows lack (null list) counts only the rows that have it, as the aggregates skip nulls
    write_domain(tmp_path, "a", [[1.0], [2.0], [3.0]], ["train"] * 3, obs={"s": [[1.0, 5.0], [2.0, 6.0], [4.0, 7.0]]})
    d = tmp_path / "domain=a"
    pq.write_table(pa.table({S.DOMAIN: ["a"] * 2, S.SPLIT: ["train"] * 2, S.EPISODE: ["e", "e"],
                             S.ACTION: pa.array([[5.0], [6.0]], pa.list_(pa.float32())),
                             S.obs_col("s"): pa.array([None, [9.0, 1.0]], pa.list_(pa.float32()))}),
                   d / "part-00001.parquet")
    st = compute_stats(steps_files(str(tmp_path)))
    assert row(st, "a", "action", 0)["count"] == 5 and row(st, "a", "action", 0)["mean"] == pytest.approx(3.4)
    s0, s1 = row(st, "a", "observation.s", 0), row(st, "a", "observation.s", 1)
    assert s0["count"] == 4 and s0["mean"] == pytest.approx(4.0) and s0["max"] == 9.0
    assert s1["count"] == 4 and s1["min"] == 1.0 and s1["q99"] == pytest.approx(np.quantile([5, 6, 7, 1], 0.99))


def test_null_inside_a_vector_is_an_error(tmp_path):
    d = tmp_path / "domain=a"
    d.mkdir()
    pq.write_table(pa.table({S.DOMAIN: ["a", "a"], S.SPLIT: ["train"] * 2, S.EPISODE: ["e", "e"],
                             S.ACTION: pa.array([[1.0, None], [2.0, 3.0]], pa.list_(pa.float32()))}),
                   d / "part-00000.parquet")
    with pytest.raises(RemixError, match="domain 'a' has a null inside a action vector"):
        compute_stats(steps_files(str(tmp_path)))


# --------------------------------------------------------------------------- the fused kernel against Polars


def _columns(n, rng):
    """Dims that exercise every branch of the kernel: heavy ties, NaN, +/-inf, a constant, a gripper."""
    i = np.arange(n)
    return np.stack([
        rng.standard_normal(n) * 3 + 1,                                # continuous
        np.where(rng.random(n) < 0.5, 0.0, rng.standard_normal(n)),    # 50% zeros: q01/q99 beside a huge tie
        (rng.random(n) < 0.5).astype(float),                          # gripper: binary, both quantiles on ties
        np.full(n, 3.25),                                             # constant: std 0
        np.where(rng.random(n) < 0.02, np.nan, rng.standard_normal(n)),  # a few NaN: moments NaN
        np.where(i == n // 2, np.nan, rng.standard_normal(n)),        # one NaN, almost surely not in the sample
        np.where(i == 7, np.inf, rng.standard_normal(n)),             # +inf: mean inf, std NaN
        np.where(i == 3, -np.inf, np.where(i == n - 60, np.inf, rng.standard_normal(n))),  # both infinities
        np.where(rng.random(n) < 0.3, -np.inf, rng.standard_normal(n)),  # q01 on -inf
        np.full(n, np.nan),                                           # every value NaN
        1e4 + rng.standard_normal(n) * 1e-3,                          # far from 0: the shifted sums keep std exact
        rng.integers(-3, 4, n).astype(float),                         # a few repeated values
    ], axis=1)


def _write_table(root, domain, acts, splits, dtype, parts, obs=None):
    """`acts` (n, w) as `parts` part files of one domain (several row groups each), lists of `dtype`."""
    n = len(acts)
    d = root / f"domain={S.safe_name(domain)}"
    d.mkdir(parents=True, exist_ok=True)
    for j, idx in enumerate(np.array_split(np.arange(n), parts)):
        w = acts.shape[1]
        flat = pa.array(acts[idx].astype(dtype).reshape(-1))
        cols = {S.DOMAIN: pa.array([domain] * len(idx)), S.SPLIT: pa.array([splits[i] for i in idx]),
                S.EPISODE: pa.array([f"{domain}/{i // 50}" for i in idx]),
                S.ACTION: pa.FixedSizeListArray.from_arrays(flat, w).cast(pa.list_(pa.from_numpy_dtype(dtype)))}
        if obs is not None:
            cols[S.obs_col("s")] = pa.array([None if v is None else list(map(float, v)) for v in (obs[i] for i in idx)],
                                            pa.list_(pa.from_numpy_dtype(dtype)))
        pq.write_table(pa.table(cols), d / f"part-{j:05d}.parquet", row_group_size=max(1, len(idx) // 3))


def _same(a, b):
    return a == b or (isinstance(a, float) and isinstance(b, float) and np.isnan(a) and np.isnan(b))


def _check_against_polars(st, files, domain, key):
    """Every stats column of `key` equals Polars' own aggregate of the exploded train values: exactly
    for count, min, max, q01, q99 and binary, to 1e-6 for mean and std."""
    df = pl.read_parquet(files).filter(pl.col(S.SPLIT) == S.TRAIN).drop_nulls(key)
    w = df[key].list.len().max()
    assert st.filter((pl.col("domain") == domain) & (pl.col("key") == key)).height == w
    for i in range(w):
        x = df.select(pl.col(key).list.get(i)).to_series()
        r = row(st, domain, key, i)
        assert r["count"] == x.len()
        for q, name in ((0.01, "q01"), (0.99, "q99")):
            assert _same(r[name], x.quantile(q, interpolation="linear")), (i, name, r[name])
        assert _same(r["min"], x.min()) and _same(r["max"], x.max()), (i, r["min"], r["max"])
        assert r["mean"] == pytest.approx(x.mean(), rel=1e-6, nan_ok=True), i
        assert r["std"] == pytest.approx(x.std(ddof=0), rel=1e-6, abs=1e-12, nan_ok=True), i
        v = x.to_numpy()  # binary: at most two values (NaN one) in the first 4096, then none outside {min, max}
        binary = np.unique(v[:4096]).size <= 2 and (v.size <= 4096 or not np.any((v != r["min"]) & (v != r["max"])))
        assert r["binary"] == binary, i


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("n", [3000, 70_000])  # all gathered (<= _SMALL), and the sampled tail thresholds
def test_fused_pass_is_polars_exact(tmp_path, dtype, n):
    rng = np.random.default_rng(n)
    acts = _columns(n, rng)
    # whole episodes held out (not the rows holding the lone NaN / infinities)
    splits = ["val" if (i // 50) % 7 == 3 else "train" for i in range(n)]
    obs = [None if rng.random() < 0.1 else [float(rng.standard_normal()), float(rng.random() < 0.5)] for _ in range(n)]
    _write_table(tmp_path, "k", acts, splits, dtype, parts=3, obs=obs)
    files = steps_files(str(tmp_path))
    st = compute_stats(files)
    _check_against_polars(st, files, "k", S.ACTION)
    _check_against_polars(st, files, "k", S.obs_col("s"))  # null vectors skipped
    # all NaN: one value for np.unique (binary) within the prefix, NaN fails the check beyond it
    binary = [False, False, True, True] + [False] * 5 + [n < 4096, False, False]
    assert st.filter(pl.col("key") == S.ACTION)["binary"].to_list() == binary


@pytest.mark.parametrize("miss", ["overflow", "nothing gathered"])
def test_tail_misses_fall_back_to_a_full_selection(tmp_path, monkeypatch, miss):
    # thresholds that put the ranks outside the gathered tails (or overflow their buffers): the rare
    # path gathers the dim and selects among all its values, with the same numbers
    import remix_core.data.stats as stats

    def bad(sample, frac, upper):
        if miss == "overflow":
            return float(sample[sample.size // 2])  # half the values beyond: past the buffers' capacity
        return -np.inf if not upper else np.inf  # nothing strictly beyond
    rng = np.random.default_rng(1)
    n = 50_000
    acts = _columns(n, rng)
    _write_table(tmp_path, "m", acts, ["train"] * n, np.float32, parts=2)
    files = steps_files(str(tmp_path))
    monkeypatch.setattr(stats, "_threshold", bad)
    _check_against_polars(compute_stats(files, [S.ACTION]), files, "m", S.ACTION)
