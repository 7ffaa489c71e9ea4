"""Ingestion on tiny in-memory sources (a real SourceReader class), plus the real Bridge shard."""

from __future__ import annotations

import importlib.util
import json
import os
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from remix_core.runtime import io, schema
from remix_core.runtime.config import Config, IngestConfig, SourceConfig
from remix_core.data.domains import assign_split
from remix_core.runtime.errors import RemixError
from remix_core.data.ingest import (ShardResult, finalize, ingest, ingest_shard, load_manifest, manifest_uri,
                                    plan_ingest, shard_key, steps_files)
from remix_core.data.sources.base import Episode, Shard
from tests.conftest import BRIDGE as SHARED_BRIDGE

JPEG = b"\xff\xd8\xff\xe0fake-jpeg\xff\xd9"


def make_ep(eid: str, t: int = 4, a: int = 2, *, scene: str | None = None, split: str | None = None,
            action: np.ndarray | None = None, task: str | None = "pick") -> Episode:
    t = action.shape[0] if action is not None else t
    act = action if action is not None else (np.arange(t * a, dtype=np.float32).reshape(t, a) + 0.5)
    return Episode(
        episode=eid, action=act,
        observations={"state": np.ones((t, 3), np.float32) * 2},
        images={"wrist": [JPEG + bytes([i]) for i in range(t)]},
        task=[task] * t if task is not None else None,
        split=split,
        fields={"scene": scene} if scene is not None else {},
    )


class MemReader:
    """A SourceReader over episodes held in a dict {shard uri: [Episode]}; counts reads."""

    def __init__(self, shards: dict[str, list[Episode]], fail_after: dict[str, int] | None = None):
        self.shards = shards
        self.fps = {u: "v1" for u in shards}
        self.fail_after = fail_after or {}
        self.reads: Counter[str] = Counter()

    def list_shards(self, cfg: SourceConfig) -> list[Shard]:
        return [Shard(uri=u, fingerprint=self.fps[u]) for u in sorted(self.shards)]

    def read_shard(self, cfg: SourceConfig, shard: Shard) -> Iterator[Episode]:
        self.reads[shard.uri] += 1
        for i, ep in enumerate(self.shards[shard.uri]):
            if i == self.fail_after.get(shard.uri, -1):
                raise OSError(f"{shard.uri}: truncated record {i}")
            # a fresh copy: ingest may normalize dtypes in place
            yield Episode(**{**ep.__dict__, "action": np.array(ep.action, copy=True)})

    def available_keys(self, cfg: SourceConfig) -> dict[str, list[str]]:
        return {"observation": ["state"], "images": ["wrist"], "action": ["action"]}


def config(*sources: SourceConfig, **ingest_kw) -> Config:
    return Config(sources=list(sources), ingest=IngestConfig(**{"workers": 1, **ingest_kw}))


def scene_source(name: str = "mem", **kw) -> SourceConfig:
    return SourceConfig(**{"name": name, "format": "parquet", "uri": f"mem://{name}", "domain": "field:scene",
                           "observation": ["state"], "images": ["wrist"], "val_fraction": 0.5, **kw})


def two_scene_reader() -> MemReader:
    return MemReader({
        "mem://s/shard-0": [make_ep(f"mem/s0/{i}", scene="kitchen" if i % 2 == 0 else "sink") for i in range(4)],
        "mem://s/shard-1": [make_ep(f"mem/s1/{i}", t=3, scene="kitchen") for i in range(3)],
    })


def read_file(uri: str) -> pa.Table:
    return pq.read_table(pa.BufferReader(io.read_bytes(uri)))


def test_schema_rows_and_manifest(tmp_path: Path):
    reader = two_scene_reader()
    out = str(tmp_path / "run")
    cfg = config(scene_source())
    man = ingest(cfg, out, readers={"mem": reader})
    files = steps_files(out)
    k0, k1 = shard_key("mem", "mem://s/shard-0"), shard_key("mem", "mem://s/shard-1")
    assert files == sorted([f"{out}/ingest/steps/domain=kitchen/part-{k0}.parquet",
                            f"{out}/ingest/steps/domain=kitchen/part-{k1}.parquet",
                            f"{out}/ingest/steps/domain=sink/part-{k0}.parquet"])
    t = read_file(f"{out}/ingest/steps/domain=kitchen/part-{k0}.parquet")
    assert t.schema.field(schema.DOMAIN).type == pa.string()
    assert t.schema.field(schema.EPISODE).type == pa.string()
    assert t.schema.field(schema.T).type == pa.int32()
    assert t.schema.field(schema.SPLIT).type == pa.string()
    assert t.schema.field(schema.ACTION).type == pa.list_(pa.float32())
    assert t.schema.field(schema.obs_col("state")).type == pa.list_(pa.float32())
    assert t.schema.field(schema.image_col("wrist")).type == pa.binary()
    assert t.schema.field(schema.TASK).type == pa.string()
    assert t.schema.field(schema.IS_FIRST).type == pa.bool_()
    assert t.schema.field(schema.IS_LAST).type == pa.bool_()
    assert t.schema.field(schema.REWARD).type == pa.float32()
    # shard-0 kitchen = episodes 0 and 2, 4 steps each
    assert t.num_rows == 8
    assert t[schema.EPISODE].to_pylist() == ["mem/s0/0"] * 4 + ["mem/s0/2"] * 4
    assert t[schema.T].to_pylist() == [0, 1, 2, 3] * 2
    assert t[schema.ACTION].to_pylist()[1] == [2.5, 3.5]
    assert t[schema.obs_col("state")].to_pylist()[0] == [2.0, 2.0, 2.0]
    assert t[schema.image_col("wrist")].to_pylist()[3] == JPEG + b"\x03"
    assert t[schema.IS_FIRST].to_pylist() == [True, False, False, False] * 2
    assert t[schema.IS_LAST].to_pylist() == [False, False, False, True] * 2
    assert t[schema.REWARD].to_pylist() == [0.0] * 8 and t[schema.TASK].to_pylist() == ["pick"] * 8
    # beside camera frames the small columns are stored uncompressed (snappy saved 0.14% of such files)
    assert pq.ParquetFile(pa.BufferReader(io.read_bytes(files[0]))).metadata.row_group(0).column(0).compression == "UNCOMPRESSED"

    # manifest on disk == returned (minus read_shards)
    on_disk = load_manifest(out)
    assert on_disk == {k: v for k, v in man.items() if k != "read_shards"}
    assert man["read_shards"] == ["mem://s/shard-0", "mem://s/shard-1"]
    assert man["rows"] == 4 * 4 + 3 * 3 and man["episodes"] == 7
    s0 = man["shards"][0]
    assert (s0["source"], s0["uri"], s0["fingerprint"], s0["rows"], s0["episodes"]) == ("mem", "mem://s/shard-0", "v1", 16, 4)
    for s in man["shards"]:
        for f in s["files"]:
            assert f["digest"].startswith("xxh3-128:") and f["digest"] == io.digest_file(io.join(out, f["path"]), like=f["digest"])
            assert f["rows"] == read_file(io.join(out, f["path"])).num_rows
    kit, sink = man["domains"]["kitchen"], man["domains"]["sink"]
    assert (kit["episodes"], kit["steps"], kit["action_dim"], kit["sources"]) == (5, 17, 2, ["mem"])
    assert (sink["episodes"], sink["steps"]) == (2, 8)
    assert kit["train_episodes"] + kit["val_episodes"] == 5 and kit["train_steps"] + kit["val_steps"] == 17
    assert kit["val_episodes"] >= 1 and kit["train_episodes"] >= 1 and sink["val_episodes"] == 1
    assert man["config_digest"] == cfg.section_digest("sources", "ingest")
    assert man["rejected"] == [] and man["tiny_domains"] == []
    # the split column agrees with the manifest's counts and overrides
    for d, info in man["domains"].items():
        rows = pa.concat_tables([read_file(u) for u in steps_files(out, d)])
        eps = {e: s for e, s in zip(rows[schema.EPISODE].to_pylist(), rows[schema.SPLIT].to_pylist())}
        assert sum(s == "val" for s in eps.values()) == info["val_episodes"]
        for e, s in eps.items():
            assert s == man["split_overrides"].get(e, assign_split(e, 0.5))


def test_rerun_add_change_remove_shards(tmp_path: Path):
    reader = two_scene_reader()
    out = str(tmp_path / "run")
    cfg = config(scene_source())
    ingest(cfg, out, readers={"mem": reader})
    assert reader.reads == Counter({"mem://s/shard-0": 1, "mem://s/shard-1": 1})
    before = io.read_bytes(manifest_uri(out))

    again = ingest(cfg, out, readers={"mem": reader})
    assert again["read_shards"] == [] and sum(reader.reads.values()) == 2
    assert io.read_bytes(manifest_uri(out)) == before

    reader.shards["mem://s/shard-2"] = [make_ep(f"mem/s2/{i}", scene="yard") for i in range(3)]
    reader.fps["mem://s/shard-2"] = "v1"
    added = ingest(cfg, out, readers={"mem": reader})
    assert added["read_shards"] == ["mem://s/shard-2"] and reader.reads["mem://s/shard-2"] == 1
    assert reader.reads["mem://s/shard-0"] == 1 and added["domains"]["yard"]["episodes"] == 3

    # shard-0 changes: its sink episodes become kitchen ones; its old sink file must go
    reader.shards["mem://s/shard-0"] = [make_ep(f"mem/s0/{i}", scene="kitchen") for i in range(2)]
    reader.fps["mem://s/shard-0"] = "v2"
    changed = ingest(cfg, out, readers={"mem": reader})
    assert changed["read_shards"] == ["mem://s/shard-0"] and reader.reads["mem://s/shard-0"] == 2
    assert "sink" not in changed["domains"]
    k0 = shard_key("mem", "mem://s/shard-0")
    assert not io.exists(f"{out}/ingest/steps/domain=sink/part-{k0}.parquet")
    assert changed["domains"]["kitchen"]["episodes"] == 5

    del reader.shards["mem://s/shard-2"]
    removed = ingest(cfg, out, readers={"mem": reader})
    assert removed["read_shards"] == [] and "yard" not in removed["domains"]
    assert not any("domain=yard" in f for f in io.glob(f"{out}/ingest/steps/*/*.parquet"))
    assert sorted(io.glob(f"{out}/ingest/steps/*/*.parquet")) == steps_files(out)

    # a changed source config re-reads that source's shards
    cfg2 = config(scene_source(val_fraction=0.2))
    ingest(cfg2, out, readers={"mem": reader})
    assert reader.reads["mem://s/shard-1"] == 2


def test_nan_reject_and_fail(tmp_path: Path):
    bad = np.array([[0.0, 1.0], [np.nan, 1.0], [0.0, np.inf]], np.float32)
    shards = {"mem://n/0": [make_ep("n/0", scene="a"), make_ep("n/1", scene="a", action=bad),
                            make_ep("n/2", scene="a"), make_ep("n/3", scene="a")]}
    man = ingest(config(scene_source()), str(tmp_path / "r"), readers={"mem": MemReader(shards)})
    assert man["domains"]["a"]["episodes"] == 3
    assert len(man["rejected"]) == 1
    rej = man["rejected"][0]
    assert (rej["episode"], rej["domain"], rej["shard"], rej["source"]) == ("n/1", "a", "mem://n/0", "mem")
    assert "1 NaN, 1 inf" in rej["reason"] and "steps [1, 2]" in rej["reason"]
    out = str(tmp_path / "f")
    with pytest.raises(RemixError) as e:
        ingest(config(scene_source(), nan_policy="fail"), out, readers={"mem": MemReader(shards)})
    assert "mem://n/0: action: episode 'n/1'" in str(e.value)
    assert not io.exists(manifest_uri(out)) and io.glob(f"{out}/ingest/steps/*/*.parquet") == []


def test_empty_domain_is_an_error(tmp_path: Path):
    nan = np.full((2, 2), np.nan, np.float32)
    shards = {"mem://e/0": [make_ep("e/0", scene="ok"), make_ep("e/1", scene="ok"),
                            make_ep("e/2", scene="broken", action=nan), make_ep("e/3", scene="broken", action=nan)]}
    with pytest.raises(RemixError, match="domain 'broken' is empty: all 2 of its episodes were rejected"):
        ingest(config(scene_source()), str(tmp_path / "r"), readers={"mem": MemReader(shards)})


def test_action_dims_must_agree_within_a_domain(tmp_path: Path):
    inside = {"mem://d/0": [make_ep("d/0", scene="a"), make_ep("d/1", a=3, scene="a")]}
    with pytest.raises(RemixError) as e:
        ingest(config(scene_source()), str(tmp_path / "r1"), readers={"mem": MemReader(inside)})
    msg = str(e.value)
    assert msg.startswith("mem://d/0: action: domain 'a'") and "action dim 3" in msg and "has 2" in msg
    across = {"mem://d/0": [make_ep("d/0", scene="a"), make_ep("d/1", scene="a")],
              "mem://d/1": [make_ep("d/2", a=7, scene="a")]}
    out = str(tmp_path / "r2")
    with pytest.raises(RemixError, match=r"mem://d/1: action: domain 'a': action dim 7 here, 2 in mem://d/0"):
        ingest(config(scene_source()), out, readers={"mem": MemReader(across)})
    assert io.glob(f"{out}/ingest/steps/*/*.parquet") == []  # the failed run leaves nothing
    # different domains may differ
    ok = {"mem://d/0": [make_ep(f"d/{i}", scene="a") for i in range(2)] + [make_ep(f"d/{i}", a=7, scene="b")
                                                                           for i in range(2, 4)]}
    man = ingest(config(scene_source()), str(tmp_path / "r3"), readers={"mem": MemReader(ok)})
    assert (man["domains"]["a"]["action_dim"], man["domains"]["b"]["action_dim"]) == (2, 7)


def test_missing_key_is_an_error(tmp_path: Path):
    shards = {"mem://k/0": [make_ep("k/0", scene="a")]}
    with pytest.raises(RemixError, match=r"sources\[mem\].observation: episode 'k/0' has no observation key\(s\) \['joint'\] \(has: state\)"):
        ingest(config(scene_source(observation=["joint"])), str(tmp_path / "r"), readers={"mem": MemReader(shards)})


def test_at_least_one_val_override_is_applied_then_reverted(tmp_path: Path):
    # val_fraction=0: the hash gives no val; one episode per domain moves to val.
    eps = [make_ep(f"v/{i}", scene="a") for i in range(4)]
    reader = MemReader({"mem://v/0": eps[:2], "mem://v/1": eps[2:]})
    out = str(tmp_path / "r")
    cfg = config(scene_source(val_fraction=0.0))
    man = ingest(cfg, out, readers={"mem": reader})
    from remix_core.data.domains import episode_hash

    smallest = min((e.episode for e in eps), key=episode_hash)
    assert man["split_overrides"] == {smallest: "val"}
    d = man["domains"]["a"]
    assert (d["train_episodes"], d["val_episodes"], d["train_steps"], d["val_steps"]) == (3, 1, 12, 4)
    rows = pa.concat_tables([read_file(u) for u in steps_files(out)])
    val_eps = {e for e, s in zip(rows[schema.EPISODE].to_pylist(), rows[schema.SPLIT].to_pylist()) if s == "val"}
    assert val_eps == {smallest}
    for s in man["shards"]:
        for f in s["files"]:
            assert f["digest"].startswith("xxh3-128:") and f["digest"] == io.digest_file(io.join(out, f["path"]), like=f["digest"])

    # a new shard brings source-split val episodes: the override is no longer needed and is undone
    reader.shards["mem://v/2"] = [make_ep(f"v/{i}", scene="a", split="val") for i in range(4, 6)]
    reader.fps["mem://v/2"] = "v1"
    man2 = ingest(cfg, out, readers={"mem": reader})
    assert man2["read_shards"] == ["mem://v/2"] and man2["split_overrides"] == {}
    d = man2["domains"]["a"]
    assert (d["train_episodes"], d["val_episodes"]) == (4, 2)
    rows = pa.concat_tables([read_file(u) for u in steps_files(out)])
    val_eps = {e for e, s in zip(rows[schema.EPISODE].to_pylist(), rows[schema.SPLIT].to_pylist()) if s == "val"}
    assert val_eps == {"v/4", "v/5"}


def test_tiny_domain_error_and_allowed(tmp_path: Path):
    shards = {"mem://t/0": [make_ep("t/0", scene="big"), make_ep("t/1", scene="big"), make_ep("t/2", scene="solo")]}
    out = str(tmp_path / "r")
    with pytest.raises(RemixError) as e:
        ingest(config(scene_source()), out, readers={"mem": MemReader(shards)})
    assert "mem://mem: sources[mem].allow_tiny_domains: domain 'solo' has only one episode" in str(e.value)
    assert not io.exists(manifest_uri(out)) and io.glob(f"{out}/ingest/steps/*/*.parquet") == []
    man = ingest(config(scene_source(allow_tiny_domains=True)), out, readers={"mem": MemReader(shards)})
    assert man["tiny_domains"] == ["solo"]
    assert (man["domains"]["solo"]["train_episodes"], man["domains"]["solo"]["val_episodes"]) == (1, 0)


@pytest.mark.parametrize("workers", [1, 2])
def test_crash_mid_shard_leaves_no_part_file_and_same_manifest(tmp_path: Path, workers: int):
    reader = two_scene_reader()
    out = str(tmp_path / "r")
    cfg = config(scene_source(), workers=workers)
    ingest(cfg, out, readers={"mem": reader})
    before = io.read_bytes(manifest_uri(out))
    files_before = sorted(io.glob(f"{out}/ingest/**/*.parquet"))
    reader.shards["mem://s/shard-2"] = [make_ep(f"mem/s2/{i}", scene="new") for i in range(5)]
    reader.shards["mem://s/shard-3"] = [make_ep(f"mem/s3/{i}", scene="new") for i in range(2)]
    reader.fps["mem://s/shard-2"] = reader.fps["mem://s/shard-3"] = "v1"
    reader.fail_after = {"mem://s/shard-3": 1}
    with pytest.raises(RemixError, match=r"^mem://s/shard-3: cannot be read \(OSError: mem://s/shard-3: truncated record 1\) "
                                         r"\(fix: check that it is a complete Parquet file"):
        ingest(cfg, out, readers={"mem": reader})  # the reader's own OSError, one line naming the shard
    assert io.read_bytes(manifest_uri(out)) == before
    assert sorted(io.glob(f"{out}/ingest/**/*.parquet")) == files_before  # shard-2's files went too
    assert not [f for _, _, fs in os.walk(out) for f in fs if f.startswith(".tmp-")]
    assert reader.reads["mem://s/shard-2"] == 1


def test_threads_give_the_same_manifest(tmp_path: Path):
    shards = {f"mem://p/{k}": [make_ep(f"p/{k}/{i}", scene=f"s{i % 3}") for i in range(6)] for k in range(4)}
    one = ingest(config(scene_source()), str(tmp_path / "a"), readers={"mem": MemReader(shards)})
    many = ingest(config(scene_source(), workers=3), str(tmp_path / "b"), readers={"mem": MemReader(shards)})
    strip = lambda m: json.loads(json.dumps({**m, "config_digest": ""}).replace(str(tmp_path / "b"), str(tmp_path / "a")))  # noqa: E731
    assert strip(many) == strip(one)


def test_regex_matching_nothing_and_unsafe_domain_names(tmp_path: Path):
    shards = {"mem://x/0": [make_ep(f"x/{i}", scene="/data/stanford/t") for i in range(2)]}
    src = scene_source(domain_regex="berkeley/([^/]+)/")
    with pytest.raises(RemixError, match="a regex that matches nothing: none of the 2 episodes match"):
        ingest(config(src), str(tmp_path / "r0"), readers={"mem": MemReader(shards)})
    shards["mem://x/0"].append(make_ep("x/9", scene="/berkeley/tk/x"))
    with pytest.raises(RemixError, match=r"value '/data/stanford/t' of episode 'x/0' does not match .* \(2 of 3"):
        ingest(config(src), str(tmp_path / "r1"), readers={"mem": MemReader(shards)})

    evil = {"mem://x/0": [make_ep(f"x/{i}", scene="../../etc") for i in range(2)]}
    out = tmp_path / "deep" / "run"
    man = ingest(config(scene_source()), str(out), readers={"mem": MemReader(evil)})
    assert list(man["domains"]) == ["../../etc"] and man["domains"]["../../etc"]["path"] == "domain=etc"
    written = [Path(p) for p in io.glob(f"{tmp_path}/**/*.parquet")]
    assert len(written) == 1 and written[0].resolve().is_relative_to((out / "ingest" / "steps").resolve())
    assert read_file(str(written[0]))[schema.DOMAIN].to_pylist()[0] == "../../etc"
    clash = {"mem://x/0": [make_ep(f"x/{i}", scene=["a b", "a_b"][i % 2]) for i in range(4)]}
    with pytest.raises(RemixError, match="both become path part 'a_b'"):
        ingest(config(scene_source()), str(tmp_path / "r2"), readers={"mem": MemReader(clash)})


def test_other_output_locations_and_prefect_style_api(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    # the output on another folder than the cwd, given as a relative path, and on an fsspec memory:// store
    (tmp_path / "cwd").mkdir()
    monkeypatch.chdir(tmp_path / "cwd")
    man = ingest(config(scene_source()), "../elsewhere/run", readers={"mem": two_scene_reader()})
    assert (tmp_path / "elsewhere" / "run" / "ingest" / "manifest.json").exists()
    assert all(os.path.exists(p) for p in steps_files("../elsewhere/run"))
    mem = ingest(config(scene_source()), "memory://remix-test/run", readers={"mem": two_scene_reader()})
    assert mem["domains"] == man["domains"]
    assert all(p.startswith("memory://remix-test/run/ingest/steps/") for p in steps_files("memory://remix-test/run"))
    assert read_file(steps_files("memory://remix-test/run")[0]).num_rows > 0

    # plan / map ingest_shard / finalize, as the Prefect layer does it; results survive a JSON round trip
    reader = two_scene_reader()
    out = str(tmp_path / "prefect")
    cfg = config(scene_source())
    plan = plan_ingest(cfg, out, {"mem": reader})
    results = [ShardResult.from_dict(json.loads(json.dumps(
        ingest_shard(s, sh, out, nan_policy=cfg.ingest.nan_policy, reader=reader).to_dict()))) for s, sh in plan.to_read]
    fin = finalize(cfg, out, results, plan=plan)
    assert fin["domains"] == man["domains"]
    with pytest.raises(RemixError, match="were not ingested"):
        finalize(cfg, str(tmp_path / "p2"), results[:1], plan=plan_ingest(cfg, str(tmp_path / "p2"), {"mem": reader}))
    # without a plan, finalize lists the shards itself; one that landed after the reads waits for the next run
    reader.shards["mem://s/shard-9"] = [make_ep(f"mem/s9/{i}", scene="kitchen") for i in range(2)]
    reader.fps["mem://s/shard-9"] = "v1"
    late = finalize(cfg, str(tmp_path / "p3"), [ingest_shard(s, sh, str(tmp_path / "p3"), reader=reader)
                                                for s, sh in plan.to_read], readers={"mem": reader})
    assert [s["uri"] for s in late["shards"]] == ["mem://s/shard-0", "mem://s/shard-1"]
    assert plan_ingest(cfg, str(tmp_path / "p3"), {"mem": reader}).to_read[0][1].uri == "mem://s/shard-9"


BRIDGE = str(SHARED_BRIDGE / "1.0.0")


@pytest.mark.skipif(importlib.util.find_spec("remix_core.data.sources.rlds") is None or not os.path.isdir(BRIDGE),
                    reason="rlds reader or Bridge debug data not available")
def test_bridge_by_scene_and_by_task_folder(tmp_path: Path):
    # The debug shard holds one scene (toysink2_bww), 4 task folders; train = 25 episodes, val = 25.
    src = SourceConfig(name="bridge", format="rlds", uri=BRIDGE, domain="field:episode_metadata/file_path",
                       domain_regex="berkeley/([^/]+)/", observation=["state"], images=["image_0"])
    out = str(tmp_path / "run")
    man = ingest(config(src), out)
    assert man["episodes"] == 50 and man["rows"] == 500 and len(man["read_shards"]) == 2
    d = man["domains"]["toysink2_bww"]
    assert list(man["domains"]) == ["toysink2_bww"]
    assert (d["train_episodes"], d["val_episodes"], d["action_dim"]) == (25, 25, 7)  # the val file, not the hash
    assert man["split_overrides"] == {}
    tables = [read_file(u) for u in steps_files(out)]
    assert [t.num_rows for t in tables] == [250, 250]
    splits = {t[schema.SPLIT][0].as_py(): set(t[schema.SPLIT].to_pylist()) for t in tables}
    assert splits == {"train": {"train"}, "val": {"val"}}
    [t] = [t for t in tables if t[schema.SPLIT][0].as_py() == "train"]  # part file names do not order the splits
    assert t.schema.field(schema.image_col("image_0")).type == pa.binary()
    assert t[schema.image_col("image_0")][0].as_py()[:2] == b"\xff\xd8"  # JPEG bytes kept as they were
    assert len(t[schema.obs_col("state")][0].as_py()) == 7
    assert t[schema.TASK][0].as_py() == "put cup from counter or drying rack into sink"
    assert ingest(config(src), out)["read_shards"] == []

    by_task = src.model_copy(update={"domain_regex": "berkeley/[^/]+/([^/]+)/",
                                     "domain_groups": {"sink": ["put_cup_from_counter_or_drying_rack_into_sink",
                                                                "flip_pot_upright_which_is_in_sink"]}})
    man = ingest(config(by_task), str(tmp_path / "tasks"))
    got = {k: (v["train_episodes"], v["val_episodes"]) for k, v in man["domains"].items()}
    assert got == {"sink": (11, 11), "put_carrot_on_plate": (8, 8), "turn_lever_vertical_to-front": (6, 6)}


def _ingest_then_rewrite_as_older_code(tmp_path: Path, part_record, stamp_record):
    """Ingest the two-scene source, then rewrite its manifest and fingerprint stamp the way an older
    version wrote them (part_record(manifest file entry, file bytes) and stamp_record(stamp entry,
    manifest file entry) edit the records in place); checks that both still verify and that a
    re-run keeps every shard without a read. Returns (output, manifest, its part-file entries)."""
    from remix_core.runtime import integrity

    reader = two_scene_reader()
    out = str(tmp_path / "run")
    cfg = config(scene_source())
    ingest(cfg, out, readers={"mem": reader})
    man = json.loads(io.read_bytes(manifest_uri(out)))
    files = [f for s in man["shards"] for f in s["files"]]
    assert files and all(f["digest"].startswith("xxh3-128:") and "sha256" not in f for f in files)
    for f in files:
        part_record(f, io.read_bytes(io.join(out, f["path"])))
    io.write_json(manifest_uri(out), man)
    stamp_uri = integrity.fingerprints_uri(io.join(out, schema.INGEST))
    stamp = json.loads(io.read_bytes(stamp_uri))
    for p, rec in stamp["files"].items():
        stamp_record(rec, next(f for f in files if f["path"] == p))
    io.write_json(stamp_uri, stamp)
    for mode in ("fingerprint", "full"):
        integrity.verify_ingest(out, man, "stats", mode)
    again = ingest(cfg, out, readers={"mem": reader})
    assert again["read_shards"] == [] and sum(reader.reads.values()) == 2
    return out, man, files


def _damage_is_caught(out: str, man: dict, files: list[dict]) -> None:
    from remix_core.runtime import integrity

    victim = io.join(out, files[0]["path"])
    data = bytearray(io.read_bytes(victim))
    data[len(data) // 2] ^= 0xFF
    Path(victim).write_bytes(bytes(data))
    with pytest.raises(integrity.IntegrityError, match="digest"):
        integrity.verify_ingest(out, man, "stats", "full")


def test_manifest_written_with_sha256_still_verifies_and_hits(tmp_path: Path):
    """Part files are digested with XXH3-128 ("xxh3-128:<hex>"); a manifest and stamp written before
    BLAKE3 (bare sha256 hex under "sha256") still verify, keep their shards on a re-run (no read), and a
    damaged part file is still caught through its recorded sha256."""
    import hashlib

    def part(f: dict, data: bytes) -> None:
        f["sha256"] = hashlib.sha256(data).hexdigest()
        del f["digest"]

    def stamp(rec: dict, f: dict) -> None:
        rec["sha256"] = f["sha256"]
        del rec["digest"]

    out, man, files = _ingest_then_rewrite_as_older_code(tmp_path, part, stamp)
    _damage_is_caught(out, man, files)
    assert io.digest_algorithm(files[0]["sha256"]) == "sha256"
    with pytest.raises(ValueError, match="valid: sha256, blake3, xxh3-128"):
        io.digest_algorithm("md5:abc")


def test_manifest_written_with_blake3_still_verifies_and_hits(tmp_path: Path):
    """A manifest and stamp of the BLAKE3 era ("blake3:<hex>" part digests) still verify, keep their
    shards on a re-run without a read, and still catch a damaged part file."""
    import blake3

    def part(f: dict, data: bytes) -> None:
        f["digest"] = "blake3:" + blake3.blake3(data).hexdigest()

    def stamp(rec: dict, f: dict) -> None:
        rec["digest"] = f["digest"]

    out, man, files = _ingest_then_rewrite_as_older_code(tmp_path, part, stamp)
    kept = json.loads(io.read_bytes(manifest_uri(out)))
    assert all(f["digest"].startswith("blake3:") for s in kept["shards"] for f in s["files"])
    _damage_is_caught(out, man, files)

