"""Known answers for weights people can trust, through the stage functions (stats, reference,
select, dro as a seed ensemble) on small generated mixtures, in this process.

- units never matter, grippers included: the same episodes with every action dim (the binary
  gripper too) x100 give the same weights;
- fair across action spaces: a 7-dim domain and a copy with every dim duplicated (14 dims) get
  the same weight relative to size;
- the ensemble: weights.json holds the members' mean, their spread and every member, seeded
  apart from the reference.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from remix_core.curation.dro import proxy_seed
from remix_core.data.ingest import ingest, steps_files
from remix_core.runtime import io, schema
from remix_core.runtime.config import parse_config
from remix_core.stages import dro, reference, select, stats

pytestmark = pytest.mark.usefixtures("one_torch_thread")

OBS, EP_LEN = 4, 20
W7 = np.random.default_rng(7).normal(size=(OBS, 6))  # the learnable map of the 6 continuous dims


def domain(name: str, kind: str, episodes: int, seed: int, scale: float = 1.0, duplicate: bool = False) -> pa.Table:
    """7-dim actions: 6 continuous dims and a gripper in {0, 1}. "learnable": a function of the
    state; "noise": independent of it. Every dim x scale; duplicate: each dim twice (14 dims)."""
    rng = np.random.default_rng(seed)
    n = episodes * EP_LEN
    obs = rng.normal(size=(n, OBS)).astype(np.float32)
    if kind == "learnable":
        act = np.concatenate([np.tanh(obs @ W7), (obs[:, :1] > 0).astype(np.float64)], axis=1)
    else:
        act = np.concatenate([rng.normal(size=(n, 6)), (rng.random((n, 1)) < 0.5).astype(np.float64)], axis=1)
    act = act * scale
    if duplicate:
        act = np.repeat(act, 2, axis=1)
    ep = np.repeat(np.arange(episodes), EP_LEN)
    return pa.table({
        schema.DOMAIN: [name] * n,
        schema.EPISODE: [f"{name}/{e}" for e in ep],
        schema.T: pa.array(np.tile(np.arange(EP_LEN), episodes), pa.int32()),
        schema.SPLIT: [schema.VAL if e % 5 == 4 else schema.TRAIN for e in ep],
        schema.ACTION: pa.array(list(act.astype(np.float32)), pa.list_(pa.float32())),
        schema.obs_col("state"): pa.array(list(obs), pa.list_(pa.float32())),
        schema.TASK: [name] * n,
    })


def renamed(t: pa.Table, name: str) -> pa.Table:
    """The same episodes under another domain name (and task): a copy of the domain."""
    n = t.num_rows
    t = t.set_column(t.schema.get_field_index(schema.DOMAIN), schema.DOMAIN, pa.array([name] * n))
    t = t.set_column(t.schema.get_field_index(schema.TASK), schema.TASK, pa.array([name] * n))
    eps = [name + "/" + e.split("/", 1)[1] for e in t[schema.EPISODE].to_pylist()]
    return t.set_column(t.schema.get_field_index(schema.EPISODE), schema.EPISODE, pa.array(eps))


def random_labels(t: pa.Table, name: str, seed: int) -> pa.Table:
    """The states of `t`, with actions drawn uniformly at random (the paper's toy: labels that carry
    no information, on states a good domain shares)."""
    t = renamed(t, name)
    rng = np.random.default_rng(seed)
    n = t.num_rows
    act = np.concatenate([rng.uniform(-1, 1, size=(n, 6)), (rng.random((n, 1)) < 0.5).astype(np.float64)], axis=1)
    return t.set_column(t.schema.get_field_index(schema.ACTION), schema.ACTION,
                        pa.array(list(act.astype(np.float32)), pa.list_(pa.float32())))


def curate(root: Path, tables: list[pa.Table], seed: int = 0, seeds: int = 2, faithful: bool = False,
           horizons: tuple[int, ...] = (1,)) -> dict:
    src = root / "src"
    for i, t in enumerate(tables):
        (src).mkdir(parents=True, exist_ok=True)
        pq.write_table(t, src / f"part-{i}.parquet")
    faithful_keys = {"reference": {"domain_embedding": False}, "dro": {"variant": "faithful", "reference": "shared"}}
    cfg = parse_config({
        "run": {"output": str(root / "out"), "seed": seed},
        "sources": [{"name": "synth", "format": "parquet", "uri": str(src), "domain": "field:domain",
                     "observation": ["state"]}],
        "bins": {"n": 32}, "model": {"hidden": 64, "layers": 2},
        "train": {"device": "cpu", "threads": 1},
        "reference": {"steps": 240, "batch_size": 64, "eval_every": 40, "lr": 3e-3,
                      **(faithful_keys["reference"] if faithful else {})},
        "dro": {"seeds": seeds, **(faithful_keys["dro"] if faithful else {})}, "mlflow": {"enabled": False}})
    ingest(cfg, cfg.run.output)
    files = steps_files(cfg.run.output)
    stats.run(cfg, files)
    ref = reference.run(cfg, files)
    sel, _ = select.run(cfg, sorted(ref.checkpoints))
    doc, members, _ = dro.run(cfg, files, ref.checkpoints[sel["step"]], sel["step"])
    assert io.read_json(dro.weights_uri(cfg.run.output)) == doc
    for h in horizons[1:]:  # DRO again, h x the chosen step, against the same references
        hcfg = cfg.model_copy(update={"dro": cfg.dro.model_copy(update={"steps": h * sel["step"]})})
        doc[f"x{h}"] = dro.run(hcfg, files, ref.checkpoints[sel["step"]], sel["step"])[0]
    return doc


def test_random_labels_on_shared_states_and_copies_at_every_horizon(tmp_path):
    """The paper's toy and two copies of one behaviour, at the chosen step and at 3x it: random
    labels on the learnable domain's own states get less than half their share; the copy gets the
    original's weight."""
    a = domain("a", "learnable", 25, 1)
    doc = curate(tmp_path, [a, renamed(a, "a_copy"), random_labels(a, "r", 3)], seeds=2, horizons=(1, 3))
    for h, d in (("1x", doc), ("3x", doc["x3"])):
        w, nat = d["weights"], d["natural"]
        assert w["r"] < 0.5 * nat["r"], (h, w)
        assert w["a"] / nat["a"] == pytest.approx(w["a_copy"] / nat["a_copy"], rel=0.1), (h, w)
    assert max(abs(doc["x3"]["weights"][k] - doc["weights"][k]) for k in doc["weights"]) <= 0.05


def test_the_faithful_recipe_reproduces_the_previous_weights_bit_for_bit(tmp_path):
    """reference.domain_embedding = false, dro.variant = "faithful", dro.reference = "shared": the
    weights main at 486d37b (before the learning_phase variant) computed for this mixture, on an
    AVX-512 machine. Bit for bit there; torch's CPU kernels differ by instruction set (an AVX2-only
    AMD EPYC gives 0.8832495 for 0.8832609: last digits that grow through the training), so the
    check is to 1e-4, far below what any change to the recipe moves."""
    doc = curate(tmp_path, [domain("a", "learnable", 25, 1), domain("n", "noise", 25, 2)], faithful=True)
    assert doc["weights"] == pytest.approx({"a": 0.8832609298956233, "n": 0.11673907010437666}, abs=1e-4)
    want = [{"a": 0.8949172128328923, "n": 0.10508278716710776}, {"a": 0.8716046469583544, "n": 0.12839535304164557}]
    assert [m["weights"] for m in doc["members"]] == [pytest.approx(w, abs=1e-4) for w in want]


def test_units_never_matter_grippers_included(tmp_path):
    a, n = domain("a", "learnable", 25, 1), domain("n", "noise", 25, 2)
    w1 = curate(tmp_path / "one", [a, n])
    w100 = curate(tmp_path / "hundred", [domain("a", "learnable", 25, 1, scale=100.0), n])
    for d in ("a", "n"):
        assert w100["weights"][d] == pytest.approx(w1["weights"][d], abs=1e-6)
        for m1, m100 in zip(w1["members"], w100["members"]):
            assert m100["weights"][d] == pytest.approx(m1["weights"][d], abs=1e-6)
    assert w1["weights"]["a"] > w1["weights"]["n"]


def test_a_domain_does_not_gain_weight_from_more_action_dims(tmp_path):
    a = domain("a", "learnable", 25, 1)
    wide = domain("a_wide", "learnable", 25, 1, duplicate=True)  # the same episodes, every dim twice
    doc = curate(tmp_path, [a, wide, domain("n", "noise", 25, 2)])
    w, nat = doc["weights"], doc["natural"]
    assert nat["a"] == nat["a_wide"]
    ratio = (w["a_wide"] / nat["a_wide"]) / (w["a"] / nat["a"])
    assert 0.85 < ratio < 1.15, (w, ratio)
    assert min(w["a"], w["a_wide"]) > 2 * w["n"]


def test_the_ensemble_is_the_members_mean_with_their_spread(tmp_path):
    doc = curate(tmp_path, [domain("a", "learnable", 25, 1), domain("n", "noise", 25, 2)], seed=5, seeds=3)
    ms = doc["members"]
    assert [m["member"] for m in ms] == [0, 1, 2] and doc["seeds"] == 3
    assert [m["seed"] for m in ms] == [proxy_seed(5, k) for k in range(3)]
    assert len({m["seed"] for m in ms}) == 3 and 5 not in {m["seed"] for m in ms}  # never the reference's seed
    w = np.array([[m["weights"][d] for d in ("a", "n")] for m in ms])
    assert [doc["weights"]["a"], doc["weights"]["n"]] == pytest.approx(w.mean(axis=0).tolist(), abs=1e-12)
    assert [doc["std"]["a"], doc["std"]["n"]] == pytest.approx(w.std(axis=0, ddof=1).tolist(), abs=1e-12)
    assert len({tuple(r) for r in w.round(9)}) == 3  # the members differ: seeded apart
    hist = pq.read_table(tmp_path / "out" / "dro" / "alpha.parquet").to_pydict()
    assert sorted(set(hist["member"])) == [0, 1, 2]
