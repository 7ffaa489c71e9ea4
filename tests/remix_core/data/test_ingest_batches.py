"""_DomainBuffer joins episodes into record batches: the part file's rows must not depend on where
the batches are cut, and tasks, flags and rewards line up with their episode's rows."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from remix_core.data import ingest as ingest_mod
from remix_core.runtime import io, schema
from remix_core.data.ingest import ingest, steps_files

from remix_core.data.ingest import shard_key
from tests.remix_core.data.test_ingest import JPEG, MemReader, config, make_ep, scene_source


def _reader() -> MemReader:
    eps = [make_ep("mem/a/0", t=3, scene="k"), make_ep("mem/a/1", t=2, scene="k", task=None),
           make_ep("mem/a/2", t=4, scene="k")]
    eps[2].is_last = np.array([False, True, False, True])  # the reader's own flags are kept
    eps[2].reward = np.array([0.0, 1.0, 0.0, 2.0], np.float32)
    return MemReader({"mem://s/shard-0": eps})


def _table(tmp: Path, name: str) -> pa.Table:
    out = str(tmp / name)
    ingest(config(scene_source(val_fraction=0.0)), out, readers={"mem": _reader()})
    (f,) = steps_files(out)
    return pq.read_table(pa.BufferReader(io.read_bytes(f)))


def test_batch_cuts_do_not_change_the_rows(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    whole = _table(tmp_path, "whole")
    monkeypatch.setattr(ingest_mod._DomainBuffer, "FLUSH_BYTES", 1)  # one batch per episode
    cut = _table(tmp_path, "cut")
    assert cut.equals(whole)
    assert whole[schema.EPISODE].to_pylist() == ["mem/a/0"] * 3 + ["mem/a/1"] * 2 + ["mem/a/2"] * 4
    assert whole[schema.T].to_pylist() == [0, 1, 2, 0, 1, 0, 1, 2, 3]
    assert whole[schema.TASK].to_pylist() == ["pick"] * 3 + [None] * 2 + ["pick"] * 4
    assert whole[schema.IS_FIRST].to_pylist() == [True, False, False, True, False, True, False, False, False]
    assert whole[schema.IS_LAST].to_pylist() == [False, False, True, False, True, False, True, False, True]
    assert whole[schema.REWARD].to_pylist() == [0.0] * 5 + [0.0, 1.0, 0.0, 2.0]
    assert whole[schema.ACTION].to_pylist()[3:5] == [[0.5, 1.5], [2.5, 3.5]]  # episode 1 restarts its actions
    assert whole[schema.image_col("wrist")].to_pylist()[5] == make_ep("x").images["wrist"][0]


def test_no_task_anywhere_is_all_null(tmp_path: Path):
    reader = MemReader({"mem://s/shard-0": [make_ep(f"mem/a/{i}", t=2, scene="k", task=None) for i in range(2)]})
    out = str(tmp_path / "run")
    ingest(config(scene_source(val_fraction=0.0)), out, readers={"mem": reader})
    (f,) = steps_files(out)
    t = pq.read_table(pa.BufferReader(io.read_bytes(f)))
    assert t[schema.TASK].null_count == 4 and t.schema.field(schema.TASK).type == pa.string()


def test_list_array_rows():
    arr = ingest_mod._list_array(np.arange(6, dtype=np.float32).reshape(3, 2))
    assert arr.to_pylist() == [[0.0, 1.0], [2.0, 3.0], [4.0, 5.0]]
    assert ingest_mod._list_array(np.zeros((2, 0), np.float32)).to_pylist() == [[], []]


def test_image_columns_have_no_statistics(tmp_path: Path):
    """Min/max of JPEG bytes serve no filter: only the other columns carry statistics."""
    out = str(tmp_path / "run")
    ingest(config(scene_source(val_fraction=0.0)), out, readers={"mem": _reader()})
    (f,) = steps_files(out)
    md = pq.ParquetFile(pa.BufferReader(io.read_bytes(f))).metadata.row_group(0)
    stats = {md.column(i).path_in_schema: md.column(i).is_stats_set for i in range(md.num_columns)}
    assert stats[schema.image_col("wrist")] is False
    assert stats[schema.T] is True and stats[schema.EPISODE] is True




def _encodings(uri: str) -> dict[str, tuple[str, ...]]:
    md = pq.ParquetFile(pa.BufferReader(io.read_bytes(uri))).metadata.row_group(0)
    return {md.column(i).path_in_schema: md.column(i).encodings for i in range(md.num_columns)}


def test_blank_camera_is_dictionary_encoded_also_after_a_split_rewrite(tmp_path: Path):
    """A camera blank in every episode of a part file writes one frame per step: stored once, in a
    dictionary page; the split-override rewrite keeps that encoding. Real frames stay plain."""
    eps = [make_ep(f"v/{i}", scene="a") for i in range(4)]
    for ep in eps:
        ep.images["top"] = [JPEG] * ep.length
        ep.blank_cameras = ("top",)
    eps[1].blank_cameras = ()  # shard 0 holds a real (not blank) episode of the camera: plain there
    reader = MemReader({"mem://v/0": eps[:2], "mem://v/1": eps[2:]})
    out = str(tmp_path / "r")
    man = ingest(config(scene_source(val_fraction=0.0, images=["wrist", "top"])), out, readers={"mem": reader})
    k0, k1 = shard_key("mem", "mem://v/0"), shard_key("mem", "mem://v/1")
    f0, f1 = (f"{out}/ingest/steps/domain=a/part-{k}.parquet" for k in (k0, k1))
    rewritten = [f["uri"] for s in man["shards"] for f in s["files"] if f["applied_overrides"]]
    assert rewritten == [f1]  # v/2 (shard 1) has the smallest hash: it moved to val, its file was rewritten
    assert "RLE_DICTIONARY" in _encodings(f1)[schema.image_col("top")]
    assert "RLE_DICTIONARY" not in _encodings(f0)[schema.image_col("top")]
    assert "RLE_DICTIONARY" not in _encodings(f0)[schema.image_col("wrist")]
    for f in (f0, f1):
        t = pq.read_table(pa.BufferReader(io.read_bytes(f)))
        assert t.schema.field(schema.image_col("top")).type == pa.binary()
        assert t[schema.image_col("top")].to_pylist() == [JPEG] * 8
    for s in man["shards"]:
        for f in s["files"]:
            assert f["digest"].startswith("xxh3-128:") and f["digest"] == io.digest_file(io.join(out, f["path"]), like=f["digest"])


def test_binary_array_equals_pa_array():
    frames = [b"", b"\xff\xd8a", bytes(range(256)) * 3, b"z"]
    arr = ingest_mod._binary_array(frames)
    assert arr.type == pa.binary() and arr.equals(pa.array(frames, pa.binary()))
    assert ingest_mod._binary_array([]).equals(pa.array([], pa.binary()))


def test_local_write_parquet_digest_and_nothing_left_on_failure(tmp_path: Path):
    """Local part files are encoded straight into the temporary file and hashed on the way: the
    digest is the file's sha256; a failed encode leaves neither the file nor a temporary."""
    import hashlib

    table = pa.table({"x": pa.array(range(1000)), "b": pa.array([bytes([i % 256]) * 50 for i in range(1000)])})
    uri = str(tmp_path / "d" / "part.parquet")
    digest = io.write_parquet(uri, table, compression="snappy")
    assert digest == hashlib.sha256(Path(uri).read_bytes()).hexdigest()
    import blake3

    b3 = io.write_parquet(str(tmp_path / "d" / "part.parquet"), table, compression="snappy", digest=io.BLAKE3)
    assert b3 == "blake3:" + blake3.blake3(Path(uri).read_bytes()).hexdigest()
    assert io.digest_file(uri, like=b3) == b3 and io.digest_file(uri, like=digest) == digest
    import xxhash

    x3 = io.write_parquet(str(tmp_path / "d" / "part.parquet"), table, compression="snappy", digest=io.XXH3)
    assert x3 == "xxh3-128:" + xxhash.xxh3_128(Path(uri).read_bytes()).hexdigest()
    assert io.digest_file(uri, like=x3) == x3 and io.digest_bytes(Path(uri).read_bytes(), like=x3) == x3
    assert pq.read_table(uri).equals(table)
    with pytest.raises(Exception):
        io.write_parquet(str(tmp_path / "d" / "bad.parquet"), table, compression="no-such-codec")
    assert sorted(p.name for p in (tmp_path / "d").iterdir()) == ["part.parquet"]


def test_part_file_compression_state_only_and_beside_cameras(tmp_path: Path):
    """State-only part files compress their columns with snappy (~15% smaller); beside camera frames
    nothing is compressed (the frames are JPEG already, snappy saved 0.14% of such a file)."""
    n = 64
    state = pa.table({schema.DOMAIN: ["d"] * n, schema.EPISODE: [f"e{i // 8}" for i in range(n)],
                      schema.ACTION: pa.array([[float(i), 0.5] for i in range(n)], pa.list_(pa.float32()))})
    with_cam = state.append_column(schema.image_col("top"), pa.array([b"\xff\xd8" + bytes([i]) for i in range(n)]))
    for table, want in ((state, "SNAPPY"), (with_cam, "UNCOMPRESSED")):
        uri = str(tmp_path / f"{want}.parquet")
        ingest_mod._write_table(uri, table)
        md = pq.read_metadata(uri).row_group(0)
        got = {md.column(i).path_in_schema: md.column(i).compression for i in range(md.num_columns)}
        assert got[schema.DOMAIN] == got[f"{schema.ACTION}.list.element"] == want
        if want == "UNCOMPRESSED":
            assert got[schema.image_col("top")] == "UNCOMPRESSED"
        assert pq.read_table(uri).equals(table)
