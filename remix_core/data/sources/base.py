"""What every source reader yields: shards (units of incremental ingestion) and episodes."""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from remix_core.runtime.config import SourceConfig


@dataclass(frozen=True)
class Shard:
    """One unit of ingestion: a file (or a file group) that is read, fingerprinted and added alone."""

    uri: str  # the shard's own URI (a TFRecord file, an HDF5 file, a LeRobot v3 data file or v2.x chunk folder)
    fingerprint: str  # size + mtime/etag, or a content hash
    split: str | None = None  # the source's own split for every episode in it ("train"/"val"), if any


@dataclass
class Episode:
    """One demonstration in memory; only one episode (or one shard) is held at a time."""

    episode: str  # unique across sources: "<source>/<split>/<shard stem>/<record index or name>"
    action: np.ndarray  # (T, A) float32
    observations: dict[str, np.ndarray] = field(default_factory=dict)  # key -> (T, D) float32
    # camera -> T encoded JPEG/PNG frames: bytes, or read-only memoryviews into the source record (RLDS)
    images: dict[str, list[bytes]] = field(default_factory=dict)
    task: list[str] | None = None  # (T,) per-step instruction / task name, if the source has one
    is_first: np.ndarray | None = None  # (T,) bool; None: derived (t == 0)
    is_last: np.ndarray | None = None  # (T,) bool; None: derived (t == T-1)
    reward: np.ndarray | None = None  # (T,) float32; None: zeros
    split: str | None = None  # the source's own split, when it has one
    fields: Mapping[str, str] = field(default_factory=dict)  # episode-level strings, e.g. "episode_metadata/file_path"
    filter_keys: tuple[str, ...] = ()  # robomimic mask/<key> memberships
    blank_cameras: tuple[str, ...] = ()  # cameras whose frames are all one constant colour

    @property
    def length(self) -> int:
        return int(self.action.shape[0])


class SourceReader(Protocol):
    def list_shards(self, cfg: SourceConfig) -> list[Shard]:
        """All shards of the source, in a stable order; raises RemixError on a missing path."""
        ...

    def read_shard(self, cfg: SourceConfig, shard: Shard) -> Iterator[Episode]:
        """Episodes of one shard, streamed; raises RemixError naming the file and field on bad data."""
        ...

    def available_keys(self, cfg: SourceConfig) -> dict[str, list[str]]:
        """{"observation": [...], "images": [...], "action": [...]} that the source holds (for error messages)."""
        ...
