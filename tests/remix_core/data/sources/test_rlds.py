"""RLDS / TFDS reader: the real 25-episode Bridge shard, synthetic shards with known numbers, corrupt shards."""

from __future__ import annotations

import io
import json
import shutil
import struct
from pathlib import Path

import fsspec
import numpy as np
import pytest
from PIL import Image
from tfrecord import example_pb2

from remix_core.runtime.config import SourceConfig
from remix_core.runtime.errors import RemixError
from remix_core.data.sources.base import Shard
from remix_core.data.sources.rlds import READER, iter_records, parse_example_index, decode_floats, decode_int64s
from remix_core.data.sources import rlds

from tests.remix_core.data.sources.tfrecord_util import features_json, frame, jpeg, make_example, write_tfds_dir
from tests.conftest import BRIDGE as SHARED_BRIDGE

BRIDGE = SHARED_BRIDGE
BRIDGE_V = BRIDGE / "1.0.0"
CAMS = ["image_0", "image_1", "image_2", "image_3"]
needs_bridge = pytest.mark.skipif(not (BRIDGE_V / "features.json").exists(), reason="bridge_debug shard absent")


def bridge_cfg(**kw) -> SourceConfig:
    args = dict(name="bridge", format="rlds", uri=str(BRIDGE_V), observation=["state"], images=CAMS)
    args.update(kw)
    return SourceConfig(**args)


@pytest.fixture(scope="module")
def bridge_episodes():
    cfg = bridge_cfg()
    return {s.split: list(READER.read_shard(cfg, s)) for s in READER.list_shards(cfg)}


# ----------------------------------------------------------------------------- the real Bridge shard


@needs_bridge
def test_bridge_list_shards_splits_order_fingerprints():
    shards = READER.list_shards(bridge_cfg())
    assert [s.split for s in shards] == ["train", "val"]
    assert [s.uri.rsplit("/", 1)[-1] for s in shards] == [
        "bridge_dataset-train.tfrecord-00000-of-00001", "bridge_dataset-val.tfrecord-00000-of-00001"]
    assert all(s.fingerprint.startswith("3475142:") for s in shards)  # size:mtime
    # the <name> dir with exactly one version subdir resolves to the same shards
    assert READER.list_shards(bridge_cfg(uri=str(BRIDGE))) == shards


@needs_bridge
def test_bridge_available_keys():
    keys = READER.available_keys(bridge_cfg())
    assert keys["observation"] == ["state"]
    assert keys["images"] == CAMS
    assert "action" in keys["action"]


@needs_bridge
def test_bridge_counts_shapes_dtypes(bridge_episodes):
    assert {k: len(v) for k, v in bridge_episodes.items()} == {"train": 25, "val": 25}
    for split, eps in bridge_episodes.items():
        for ep in eps:
            assert ep.split == split
            assert ep.length == 10
            assert ep.action.shape == (10, 7) and ep.action.dtype == np.float32
            assert ep.observations["state"].shape == (10, 7) and ep.observations["state"].dtype == np.float32
            assert ep.is_first.dtype == bool and ep.is_first.tolist() == [True] + [False] * 9
            assert ep.is_last.shape == (10,) and ep.reward.shape == (10,) and ep.reward.dtype == np.float32
            assert set(ep.images) == set(CAMS) and all(len(ep.images[c]) == 10 for c in CAMS)
            assert np.isfinite(ep.action).all()
    # the gripper dim (last) is in [0, 1] and the rotations are small
    a = np.concatenate([e.action for e in bridge_episodes["train"]])
    assert a[:, 6].min() >= 0.0 and a[:, 6].max() <= 1.0


@needs_bridge
def test_bridge_action_matches_protobuf_decoding(bridge_episodes):
    """The wire-format parser agrees with the protobuf classes, value for value."""
    path = str(BRIDGE_V / "bridge_dataset-train.tfrecord-00000-of-00001")
    with open(path, "rb") as f:
        recs = list(iter_records(f, path))
    assert len(recs) == 25
    for i in (0, 7, 24):
        ex = example_pb2.Example()
        ex.ParseFromString(recs[i])
        feat = ex.features.feature
        want = np.array(feat["steps/action"].float_list.value, np.float32).reshape(10, 7)
        np.testing.assert_array_equal(bridge_episodes["train"][i].action, want)
        want_s = np.array(feat["steps/observation/state"].float_list.value, np.float32).reshape(10, 7)
        np.testing.assert_array_equal(bridge_episodes["train"][i].observations["state"], want_s)
        assert bridge_episodes["train"][i].images["image_0"] == list(feat["steps/observation/image_0"].bytes_list.value)


@needs_bridge
def test_bridge_images_are_64x64_jpegs(bridge_episodes):
    ep = bridge_episodes["train"][0]
    for cam in CAMS:
        for b in ep.images[cam][:3]:
            assert isinstance(b, (bytes, memoryview)) and bytes(b[:2]) == b"\xff\xd8"  # a view: frames are most of it
            im = np.asarray(Image.open(io.BytesIO(b)))
            assert im.shape == (64, 64, 3) and im.dtype == np.uint8


@needs_bridge
def test_bridge_blank_camera_3_reported_cameras_0_2_not(bridge_episodes):
    for eps in bridge_episodes.values():
        for ep in eps:
            assert ep.blank_cameras == ("image_3",)
            assert len(ep.images["image_3"]) == 10  # real data is never dropped, blank frames neither
    # has_image_k flags are not trusted: they say 0 although cameras 0-2 are real
    assert bridge_episodes["train"][0].fields["episode_metadata/has_image_0"] == "0"
    # only requested cameras are checked
    eps = list(READER.read_shard(bridge_cfg(images=["image_0"]), READER.list_shards(bridge_cfg())[0]))
    assert all(e.blank_cameras == () for e in eps)


@needs_bridge
def test_bridge_ids_language_fields(bridge_episodes):
    eps = bridge_episodes["train"] + bridge_episodes["val"]
    ids = [e.episode for e in eps]
    assert len(set(ids)) == 50
    assert ids[0] == "bridge/train/bridge_dataset-train.tfrecord-00000-of-00001/0"
    assert ids[-1] == "bridge/val/bridge_dataset-val.tfrecord-00000-of-00001/24"
    tasks = {e.task[0] for e in eps}
    assert "put carrot on plate" in tasks
    for e in eps:
        assert len(e.task) == 10 and len(set(e.task)) == 1 and isinstance(e.task[0], str) and e.task[0]
        assert "/berkeley/toysink2_bww/" in e.fields["episode_metadata/file_path"]
        assert e.fields["episode_metadata/episode_id"].isdigit()
    carrots = [e for e in eps if "/put_carrot_on_plate/" in e.fields["episode_metadata/file_path"]]
    assert len(carrots) == 16 and all(e.task[0] == "put carrot on plate" for e in carrots)


@needs_bridge
@pytest.mark.parametrize("kw,field,listed", [
    (dict(observation=["joint_pos"]), "sources[bridge].observation", "state"),
    (dict(images=["wrist"]), "sources[bridge].images", "image_3"),
    (dict(action="actions"), "sources[bridge].action", "action"),
])
def test_bridge_missing_key_lists_available(kw, field, listed):
    cfg = bridge_cfg(**kw)
    with pytest.raises(RemixError) as ei:
        next(iter(READER.read_shard(cfg, READER.list_shards(cfg)[0])))
    msg = str(ei.value)
    assert "\n" not in msg
    assert "bridge_dataset-train.tfrecord-00000-of-00001" in msg and field in msg and listed in msg


def _corrupt_copy(tmp_path: Path, mutate) -> tuple[SourceConfig, Shard]:
    dst = tmp_path / "1.0.0"
    dst.mkdir()
    for name in ("features.json", "dataset_info.json"):
        shutil.copy(BRIDGE_V / name, dst / name)
    data = bytearray((BRIDGE_V / "bridge_dataset-train.tfrecord-00000-of-00001").read_bytes())
    (dst / "bridge_dataset-train.tfrecord-00000-of-00001").write_bytes(bytes(mutate(data)))
    shutil.copy(BRIDGE_V / "bridge_dataset-val.tfrecord-00000-of-00001", dst)
    cfg = bridge_cfg(uri=str(dst))
    return cfg, READER.list_shards(cfg)[0]


def _first_len(data: bytes) -> int:
    return struct.unpack("<Q", data[:8])[0]


@needs_bridge
def test_truncated_shard_raises_one_line(tmp_path):
    def cut(d):
        return d[: len(d) - 1000]  # inside the last record
    cfg, shard = _corrupt_copy(tmp_path, cut)
    with pytest.raises(RemixError) as ei:
        list(READER.read_shard(cfg, shard))
    msg = str(ei.value)
    assert "\n" not in msg and shard.uri in msg and "record 24" in msg and "truncated record" in msg
    assert "re-download" in msg


@needs_bridge
@pytest.mark.parametrize("where", ["data", "length"])
def test_flipped_byte_raises_bad_crc(tmp_path, where):
    def flip(d):
        n = _first_len(d)
        pos = 12 + n + 16 + 5000 if where == "data" else 12 + n + 16 + 2  # in record 1
        d[pos] ^= 0x01
        return d
    cfg, shard = _corrupt_copy(tmp_path, flip)
    it = READER.read_shard(cfg, shard)
    next(it)  # record 0 is intact
    with pytest.raises(RemixError) as ei:
        next(it)
    msg = str(ei.value)
    assert "\n" not in msg and shard.uri in msg and "record 1" in msg and "bad CRC" in msg


# ----------------------------------------------------------------------------- synthetic shards


def _synthetic_records() -> tuple[list[bytes], list[dict]]:
    rng = np.random.default_rng(0)
    real = [rng.integers(0, 256, (8, 8, 3), dtype=np.uint8) for _ in range(3)]
    grey = np.full((8, 8, 3), 128, np.uint8)
    eps = [
        dict(action=np.array([[0.5, -1.25], [3.0e-10, 1e6], [-0.0, 7.0]], np.float32),
             state=np.array([[1, 2, 3], [4, 5, 6], [7, 8, 9]], np.float32) / 8,
             cam0=[jpeg(x) for x in real], cam1=[jpeg(grey)] * 3,
             task=["pick the red block"] * 3, reward=[0.0, 0.0, 1.0], episode_id=-7, path="scene_a/ep0"),
        dict(action=np.array([[1.0, 2.0], [-3.5, 0.125]], np.float32),
             state=np.array([[0.25, 0.5, 0.75], [1.0, 1.5, 2.0]], np.float32),
             cam0=[jpeg(grey), jpeg(real[0])], cam1=[jpeg(grey), jpeg(np.zeros((8, 8, 3), np.uint8))],
             task=["stack cups", "stack cups"], reward=[0.0, 0.5], episode_id=300, path="scene_b/ep1"),
    ]
    recs = []
    for e in eps:
        T = len(e["action"])
        recs.append(make_example({
            "steps/action": e["action"], "steps/observation/state": e["state"],
            "steps/observation/cam0": e["cam0"], "steps/observation/cam1": e["cam1"],
            "steps/language_instruction": e["task"], "steps/reward": [float(r) for r in e["reward"]],
            "steps/is_first": [1] + [0] * (T - 1), "steps/is_last": [0] * (T - 1) + [1],
            "episode_metadata/episode_id": [e["episode_id"]], "episode_metadata/file_path": [e["path"]],
        }))
    return recs, eps


def _synthetic_dir(root: Path) -> Path:
    recs, _ = _synthetic_records()
    return write_tfds_dir(root / "toy" / "0.1.0", "toy", {"train": [recs[:1], recs[1:]], "val": [recs[:1]]},
                          features_json(2, 3, ["cam0", "cam1"]))


def toy_cfg(uri, **kw) -> SourceConfig:
    args = dict(name="toy", format="rlds", uri=str(uri), observation=["state"], images=["cam0", "cam1"])
    args.update(kw)
    return SourceConfig(**args)


def test_synthetic_round_trip_exact(tmp_path):
    root = _synthetic_dir(tmp_path)
    _, want = _synthetic_records()
    cfg = toy_cfg(root)
    shards = READER.list_shards(cfg)
    assert [(s.split, s.uri.rsplit("/", 1)[-1]) for s in shards] == [
        ("train", "toy-train.tfrecord-00000-of-00002"), ("train", "toy-train.tfrecord-00001-of-00002"),
        ("val", "toy-val.tfrecord-00000-of-00001")]
    got = [e for s in shards for e in READER.read_shard(cfg, s)]
    assert [e.episode for e in got] == ["toy/train/toy-train.tfrecord-00000-of-00002/0",
                                        "toy/train/toy-train.tfrecord-00001-of-00002/0",
                                        "toy/val/toy-val.tfrecord-00000-of-00001/0"]
    for e, w in zip(got, [want[0], want[1], want[0]], strict=True):
        np.testing.assert_array_equal(e.action, w["action"])  # bit-exact float32
        np.testing.assert_array_equal(e.observations["state"], w["state"])
        assert e.images == {"cam0": w["cam0"], "cam1": w["cam1"]}
        assert e.task == w["task"]
        np.testing.assert_array_equal(e.reward, np.array(w["reward"], np.float32))
        assert e.is_first.tolist() == [True] + [False] * (e.length - 1)
        assert e.is_last.tolist() == [False] * (e.length - 1) + [True]
        assert e.fields == {"episode_metadata/episode_id": str(w["episode_id"]), "episode_metadata/file_path": w["path"]}
    # episode 0: cam1 all the same grey -> blank; episode 1: cam1 grey then black -> two colours, not blank
    assert [e.blank_cameras for e in got] == [("cam1",), (), ("cam1",)]
    assert got[0].action[1, 1] == np.float32(1e6) and got[0].action[1, 0] == np.float32(3.0e-10)
    assert got[0].fields["episode_metadata/episode_id"] == "-7"  # 10-byte negative varint


def test_frames_are_bytes_and_blank_cameras_are_found(tmp_path):
    """Frames come back as bytes (upb copies them out of the record, so no frame keeps a record's
    bulk alive), equal to what was written; blank cameras are told apart per episode."""
    big = jpeg(np.random.default_rng(1).integers(0, 256, (32, 32, 3), dtype=np.uint8))
    small = [jpeg(np.full((8, 8, 3), 9, np.uint8))] * 2
    recs = [make_example({"steps/action": np.zeros((2, 2), np.float32), "steps/observation/state": np.zeros((2, 3), np.float32),
                          "steps/observation/cam0": [big, big], "steps/observation/cam1": small,
                          "steps/is_first": [1, 0]}),
            make_example({"steps/action": np.zeros((2, 2), np.float32), "steps/observation/state": np.zeros((2, 3), np.float32),
                          "steps/observation/cam0": small, "steps/observation/cam1": small, "steps/is_first": [1, 0],
                          "steps/depth": np.zeros(20000, np.float32)})]
    root = write_tfds_dir(tmp_path / "toy" / "0.1.0", "toy", {"train": [recs]}, features_json(2, 3, ["cam0", "cam1"]))
    cfg = toy_cfg(root)
    ep0, ep1 = READER.read_shard(cfg, READER.list_shards(cfg)[0])
    assert all(type(f) is bytes for f in ep0.images["cam0"] + ep0.images["cam1"] + ep1.images["cam0"] + ep1.images["cam1"])
    assert ep0.images == {"cam0": [big, big], "cam1": small} and ep1.images == {"cam0": small, "cam1": small}
    assert ep0.blank_cameras == ("cam1",) and ep1.blank_cameras == ("cam0", "cam1")
    assert all(type(k) is bytes for k in list(rlds._BLANK_CACHE) + list(rlds._JPEG_HEADERS))


def test_features_json_is_read_again_when_it_changes(tmp_path):
    """features.json is parsed once per (URI, fingerprint), not once per shard: an edit is seen."""
    root = _synthetic_dir(tmp_path)
    cfg = toy_cfg(root)
    assert READER.available_keys(cfg)["images"] == ["cam0", "cam1"]
    assert READER._specs(cfg) is READER._specs(cfg)
    (root / "features.json").write_text(json.dumps(features_json(2, 3, ["cam0", "cam1", "wrist"])))
    assert READER.available_keys(cfg)["images"] == ["cam0", "cam1", "wrist"]


def test_synthetic_without_dataset_info_globs_shards(tmp_path):
    root = _synthetic_dir(tmp_path)
    (root / "dataset_info.json").unlink()
    shards = READER.list_shards(toy_cfg(root))
    assert [s.split for s in shards] == ["train", "train", "val"]


def test_missing_shard_named(tmp_path):
    root = _synthetic_dir(tmp_path)
    (root / "toy-train.tfrecord-00001-of-00002").unlink()
    with pytest.raises(RemixError, match=r"toy-train\.tfrecord-00001-of-00002.*missing"):
        READER.list_shards(toy_cfg(root))


def test_missing_dir_and_missing_features(tmp_path):
    with pytest.raises(RemixError) as ei:
        READER.list_shards(toy_cfg(tmp_path / "nope"))
    assert str(tmp_path / "nope") in str(ei.value) and "fix:" in str(ei.value)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(RemixError) as ei:
        READER.list_shards(toy_cfg(empty))
    assert "features.json" in str(ei.value) and str(empty) in str(ei.value)


def test_name_dir_with_one_or_several_versions(tmp_path):
    root = _synthetic_dir(tmp_path)
    assert READER.list_shards(toy_cfg(root.parent)) == READER.list_shards(toy_cfg(root))
    shutil.copytree(root, root.parent / "0.2.0")
    with pytest.raises(RemixError, match=r"several TFDS versions here \(0\.1\.0, 0\.2\.0\)"):
        READER.list_shards(toy_cfg(root.parent))


def test_memory_filesystem_uri(tmp_path):
    """A non-local fsspec URI: nothing may treat it as a local path."""
    local = _synthetic_dir(tmp_path)
    mem = fsspec.filesystem("memory")
    for p in local.iterdir():
        mem.pipe(f"/remixtest/toy/0.1.0/{p.name}", p.read_bytes())
    try:
        cfg = toy_cfg("memory://remixtest/toy")
        shards = READER.list_shards(cfg)
        assert len(shards) == 3 and all(s.uri.startswith("memory://") and "remixtest/toy/0.1.0/toy-" in s.uri for s in shards)
        eps = [e for s in shards for e in READER.read_shard(cfg, s)]
        assert [e.length for e in eps] == [3, 2, 3]
        assert READER.available_keys(cfg)["images"] == ["cam0", "cam1"]
    finally:
        mem.rm("/remixtest", recursive=True)


def test_wire_format_unpacked_and_multibyte():
    """Unpacked floats (wire type 5) and varints (wire type 0) parse like packed ones."""
    def varint(n: int) -> bytes:
        n &= (1 << 64) - 1
        out = bytearray()
        while True:
            b = n & 0x7F
            n >>= 7
            if n:
                out.append(b | 0x80)
            else:
                out.append(b)
                return bytes(out)

    def ld(num: int, payload: bytes) -> bytes:
        return varint(num << 3 | 2) + varint(len(payload)) + payload

    floats = b"".join(varint(1 << 3 | 5) + struct.pack("<f", v) for v in (1.5, -2.0))
    ints = b"".join(varint(1 << 3 | 0) + varint(v) for v in (1, 300, -1))
    packed = ld(1, b"".join(varint(v) for v in (0, 127, 128, 2**40, -5)))
    feats = [(b"f", ld(2, floats)), (b"i", ld(3, ints)), (b"p", ld(3, packed))]
    ex = ld(1, b"".join(ld(1, ld(1, k) + ld(2, v)) for k, v in feats))
    idx = parse_example_index(ex)
    assert decode_floats(idx["f"]).tolist() == [1.5, -2.0]
    assert decode_int64s(idx["i"]).tolist() == [1, 300, -1]
    assert decode_int64s(idx["p"]).tolist() == [0, 127, 128, 2**40, -5]


def test_malformed_example_with_good_crc(tmp_path):
    root = _synthetic_dir(tmp_path)
    shard = root / "toy-val.tfrecord-00000-of-00001"
    shard.write_bytes(frame(b"\x0a\xff\xff\xff\x0f\x01"))  # Example.features claims 4 GB
    cfg = toy_cfg(root)
    s = [x for x in READER.list_shards(cfg) if x.split == "val"][0]
    with pytest.raises(RemixError, match="record 0: malformed tf.train.Example"):
        list(READER.read_shard(cfg, s))


def test_synthetic_features_json_is_valid_json(tmp_path):
    root = _synthetic_dir(tmp_path)
    keys = READER.available_keys(toy_cfg(root))
    assert keys == {"observation": ["state"], "images": ["cam0", "cam1"], "action": ["action"]}
    assert json.loads((root / "dataset_info.json").read_text())["splits"][0]["shardLengths"] == ["1", "1"]


def _jpeg_variant(rgb: np.ndarray, **save) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", **save)
    return buf.getvalue()


@pytest.mark.parametrize("save", [dict(quality=95), dict(quality=100, subsampling=0), dict(quality=50, subsampling=2),
                                  dict(quality=90, progressive=True), dict(quality=90, restart_marker_blocks=1)])
@pytest.mark.parametrize("size", [(64, 64), (37, 50), (240, 320)])
def test_blank_detection_across_jpeg_variants(save, size):
    """Constant frames are blank whatever the encoding; one changed pixel or real texture is not."""
    from remix_core.data.sources.rlds import _all_blank, _jpeg_has_detail

    const = np.full((*size, 3), (30, 60, 90), np.uint8)
    assert _all_blank([_jpeg_variant(const, **save)] * 2)
    assert not _jpeg_has_detail(_jpeg_variant(const, **save))  # the fast path never calls a blank frame real
    dot = const.copy()
    dot[size[0] // 2, size[1] // 2] = (255, 255, 255)
    assert not _all_blank([_jpeg_variant(dot, **save)])
    noise = np.random.default_rng(1).integers(0, 256, (*size, 3), dtype=np.uint8)
    assert not _all_blank([_jpeg_variant(noise, **save)])
    # two different constant colours across frames: not one blank camera
    assert not _all_blank([_jpeg_variant(const, **save), _jpeg_variant(np.zeros_like(const), **save)])


def test_blank_detection_greyscale_and_png():
    from remix_core.data.sources.rlds import _all_blank

    grey = np.full((16, 16), 7, np.uint8)
    buf = io.BytesIO()
    Image.fromarray(grey).save(buf, format="JPEG")
    assert _all_blank([buf.getvalue()])
    png = io.BytesIO()
    Image.fromarray(np.zeros((16, 16, 3), np.uint8)).save(png, format="PNG")
    assert _all_blank([png.getvalue()])
    assert not _all_blank([b"not an image"])


def test_bytes_encoded_tensor_and_empty_episode(tmp_path):
    """A tensor stored with encoding="bytes" (raw little-endian per step) and a T=0 episode."""
    feats = features_json(2, 3, [])
    obs = feats["featuresDict"]["features"]["steps"]["sequence"]["feature"]["featuresDict"]["features"]["observation"]
    obs["featuresDict"]["features"]["state"]["tensor"]["encoding"] = "bytes"
    state = np.array([[1.5, -2.0, 3.25], [0.0, 8.0, -1e-3]], np.float32)
    rec = make_example({"steps/action": np.array([[1.0, 2.0], [3.0, 4.0]], np.float32),
                        "steps/observation/state": [row.astype("<f4").tobytes() for row in state],
                        "steps/is_first": [1, 0], "steps/is_last": [0, 1]})
    empty = make_example({"steps/action": np.zeros((0, 2), np.float32), "steps/observation/state": [],
                          "steps/is_first": np.zeros(0, np.int64)})
    root = write_tfds_dir(tmp_path / "b" / "1.0.0", "b", {"train": [[rec, empty]]}, feats)
    cfg = toy_cfg(root, images=[])
    eps = list(READER.read_shard(cfg, READER.list_shards(cfg)[0]))
    np.testing.assert_array_equal(eps[0].observations["state"], state)
    assert eps[0].task is None  # no language in these records, and the task key was left at its default
    assert eps[1].length == 0 and eps[1].action.shape == (0, 2) and eps[1].observations["state"].shape == (0, 3)


class _Trickle(io.RawIOBase):
    """A raw stream that hands out at most 7 bytes a call (as a socket or remote file may)."""

    def __init__(self, data: bytes):
        self._b = io.BytesIO(data)

    def readable(self) -> bool:
        return True

    def readinto(self, b) -> int:  # type: ignore[override]
        chunk = self._b.read(min(7, len(b)))
        b[:len(chunk)] = chunk
        return len(chunk)


def test_iter_records_into_one_buffer_gives_the_same_records():
    """reuse=True reads every record into one buffer (a view valid until the next record): the same
    records as fresh reads, whatever sizes come in any order, through a buffer that fills it in parts;
    a truncated stream still fails naming the record."""
    recs = [b"a" * 5, b"b" * 300, b"", b"c" * 40, b"d" * 2000]
    data = b"".join(frame(r) for r in recs)
    fresh = list(iter_records(io.BytesIO(data), "x"))
    assert fresh == recs
    reused = [bytes(r) for r in iter_records(io.BytesIO(data), "x", reuse=True)]
    trickled = [bytes(r) for r in iter_records(io.BufferedReader(_Trickle(data), 3), "x", reuse=True)]
    assert reused == trickled == recs
    with pytest.raises(RemixError, match="record 4: truncated record"):
        list(iter_records(io.BytesIO(data[:-3]), "x", reuse=True))
