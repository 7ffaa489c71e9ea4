"""Domain rules and train/val splits, per source.

A domain is a named group of episodes that Re-Mix weighs as one unit. Each source names its
episodes' domains by one rule (SourceConfig.domain):

- ``"source"``: the source name;
- ``"filter_key"``: the robomimic ``mask/<key>`` the demo belongs to (``domain_order`` ranks
  keys when a demo is in several: the first listed wins; keys not listed rank after the listed
  ones, and two unlisted keys on one demo are a conflict);
- ``"field:<name>"``: ``Episode.fields[<name>]`` (``field:task``: the episode's first task
  string), optionally through ``domain_regex`` (the first capture group is the domain).

``domain_groups`` ({group: [raw values]}) then merges raw values into named domains; raw values
in no group keep their own name.

Splits: the source's own split where it has one (``Episode.split`` or ``Shard.split``), else a
stable hash of the episode id (sha256, never Python's salted ``hash()``). ``finalize_splits``
then makes sure every domain with >= 2 episodes has at least one train episode and at least
min(min_val_episodes, max(1, episodes // 4)) val episodes (enough for checkpoint selection to tell
a rise of the validation loss from its noise, never more than a quarter of a small domain), moving
the train episodes with the smallest hashes, chosen from per-domain summaries only (so shards stay
independent: see remix_core.data.ingest).
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from remix_core.runtime import schema
from remix_core.runtime.config import SourceConfig
from remix_core.runtime.errors import RemixError
from remix_core.data.sources.base import Episode, Shard

FIELD_PREFIX = "field:"


class DomainMismatch(RemixError):
    """An episode's value did not match domain_regex (ingest collects these to say how many)."""

    def __init__(self, file: str | None, field: str | None, value: str, regex: str, episode: str):
        self.value = value
        self.regex = regex
        self.episode = episode
        super().__init__(file, field, f"value {value!r} of episode {episode!r} does not match domain_regex {regex!r}",
                         "fix domain_regex so its capture group matches every episode's value")


class DomainRule:
    """The domain of each episode of one source; built once per source (validates the groups)."""

    def __init__(self, cfg: SourceConfig):
        self.cfg = cfg
        self.regex = re.compile(cfg.domain_regex) if cfg.domain_regex else None
        self.group_of: dict[str, str] = {}
        for group, raws in cfg.domain_groups.items():
            for raw in raws:
                if raw in self.group_of and self.group_of[raw] != group:
                    raise RemixError(cfg.uri, f"sources[{cfg.name}].domain_groups",
                                     f"raw value {raw!r} is in groups {self.group_of[raw]!r} and {group!r}",
                                     "list each raw value in one group only")
                self.group_of[raw] = group
        if self.regex is not None and cfg.domain in ("source", "filter_key"):
            raise RemixError(cfg.uri, f"sources[{cfg.name}].domain_regex",
                             f"domain_regex applies to 'field:<name>' rules, not {cfg.domain!r}",
                             "remove domain_regex or use domain = 'field:<name>'")

    @property
    def field(self) -> str | None:
        return self.cfg.domain[len(FIELD_PREFIX):] if self.cfg.domain.startswith(FIELD_PREFIX) else None

    def raw(self, ep: Episode) -> str:
        """The raw domain value before grouping; raises RemixError (DomainMismatch for the regex)."""
        cfg = self.cfg
        if cfg.domain == "source":
            return cfg.name
        if cfg.domain == "filter_key":
            return self._filter_key(ep)
        name = self.field
        value: str | None
        if name == "task" and "task" not in ep.fields:
            value = ep.task[0] if ep.task else None
            if value is None:
                raise RemixError(cfg.uri, f"sources[{cfg.name}].domain",
                                 f"episode {ep.episode!r} has no task string for domain rule 'field:task'",
                                 "set task = '<key>' to the source's instruction key, or use another domain rule")
        else:
            value = ep.fields.get(name)  # type: ignore[arg-type]
            if value is None:
                have = ", ".join(sorted(ep.fields)) or "none"
                raise RemixError(cfg.uri, f"sources[{cfg.name}].domain",
                                 f"episode {ep.episode!r} has no field {name!r} (fields: {have})",
                                 "use one of the episode's fields in domain = 'field:<name>'")
        value = str(value)
        if self.regex is None:
            return value
        m = self.regex.search(value)
        if m is None or m.group(1) is None:
            raise DomainMismatch(cfg.uri, f"sources[{cfg.name}].domain_regex", value, self.regex.pattern, ep.episode)
        return m.group(1)

    def _filter_key(self, ep: Episode) -> str:
        cfg = self.cfg
        keys = list(dict.fromkeys(ep.filter_keys))
        if not keys:
            raise RemixError(cfg.uri, f"sources[{cfg.name}].domain",
                             f"demo {ep.episode!r} is in no filter key (mask/<key>)",
                             "add the demo to a mask/<key> list, or use domain = 'source'")
        ranked = [k for k in cfg.domain_order if k in keys]
        if ranked:
            return ranked[0]
        if len(keys) == 1:
            return keys[0]
        raise RemixError(cfg.uri, f"sources[{cfg.name}].domain_order",
                         f"demo {ep.episode!r} is in several filter keys {sorted(keys)}",
                         "list the keys in domain_order to say which wins")

    def __call__(self, ep: Episode) -> str:
        raw = self.raw(ep)
        return self.group_of.get(raw, raw)


def resolve_domain(cfg: SourceConfig, ep: Episode) -> str:
    """One-off domain of one episode (build a DomainRule to resolve many)."""
    return DomainRule(cfg)(ep)


# --- splits ---------------------------------------------------------------------------------


def episode_hash(episode_id: str) -> str:
    """sha256 hex of the episode id: stable across processes, machines and Python versions."""
    return hashlib.sha256(episode_id.encode()).hexdigest()


def assign_split(episode_id: str, val_fraction: float) -> str:
    """'val' for a stable `val_fraction` share of ids, else 'train'."""
    u = int(episode_hash(episode_id)[:16], 16) / float(1 << 64)  # uniform in [0, 1)
    return schema.VAL if u < val_fraction else schema.TRAIN


_SPLIT_NAMES = {"train": schema.TRAIN, "val": schema.VAL}


def base_split(ep: Episode, shard: Shard | None, val_fraction: float, file: str | None = None) -> str:
    """The source's own split where it has one (episode, then shard), else the hash split."""
    own = ep.split if ep.split is not None else (shard.split if shard is not None else None)
    if own is None:
        return assign_split(ep.episode, val_fraction)
    if own not in _SPLIT_NAMES:
        raise RemixError(file, "split", f"episode {ep.episode!r} has source split {own!r}",
                         "the reader must give split 'train' or 'val'")
    return _SPLIT_NAMES[own]


@dataclass
class SplitSummary:
    """What finalize_splits needs of one domain: counts plus the override candidates."""

    train_episodes: int = 0
    val_episodes: int = 0
    train_cands: tuple[tuple[str, str], ...] = ()  # (hash, episode id) of the smallest-hash train episodes, sorted
    max_val: tuple[str, str] | None = None  # (hash, episode id) of the val episode with the largest hash
    keep: int = 1  # how many train candidates to keep (the most val episodes an override may add)

    def add(self, episode_id: str, split: str, h: str | None = None) -> None:
        """Count one episode; `h`: its episode_hash when the caller has it already."""
        key = (episode_hash(episode_id) if h is None else h, episode_id)
        if split == schema.VAL:
            self.val_episodes += 1
            if self.max_val is None or key > self.max_val:
                self.max_val = key
        else:
            self.train_episodes += 1
            self.train_cands = tuple(sorted((*self.train_cands, key))[: self.keep])

    def merge(self, other: SplitSummary) -> SplitSummary:
        keep = max(self.keep, other.keep)
        cands_v = [c for c in (self.max_val, other.max_val) if c is not None]
        return SplitSummary(self.train_episodes + other.train_episodes, self.val_episodes + other.val_episodes,
                            tuple(sorted(set(self.train_cands) | set(other.train_cands))[:keep]),
                            max(cands_v) if cands_v else None, keep)

    @property
    def episodes(self) -> int:
        return self.train_episodes + self.val_episodes


def val_floor(episodes: int, min_val_episodes: int) -> int:
    """The fewest val episodes a domain of `episodes` episodes gets: min_val_episodes, at most a
    quarter of the domain, at least one (for 2 or more episodes)."""
    return 0 if episodes < 2 else min(max(1, min_val_episodes), max(1, episodes // 4))


def summarize(episodes: Iterable[tuple[str, str]], keep: int = 1) -> SplitSummary:
    """SplitSummary of (episode id, split) pairs."""
    s = SplitSummary(keep=keep)
    for ep, split in episodes:
        s.add(ep, split)
    return s


@dataclass
class SplitPlan:
    overrides: dict[str, str]  # episode id -> split that replaces its base split
    tiny_domains: list[str]  # domains with one episode, kept all-train (allow_tiny_domains)


def finalize_splits(summaries: Mapping[str, SplitSummary], allow_tiny: Mapping[str, bool] | bool = False,
                    origin: Mapping[str, tuple[str | None, str | None]] | None = None,
                    min_val: Mapping[str, int] | int = 1) -> SplitPlan:
    """At least val_floor(episodes, min_val[domain]) val and one train episode per domain of >= 2
    episodes; tiny domains all-train.

    A domain whose base splits gave too few val episodes moves its train episodes with the smallest
    hashes to val; one that gave only val moves its val episode with the largest hash to train. A
    one-episode domain is a RemixError unless allow_tiny[domain]; `origin[domain]` = (file, source
    name) for the message.
    """
    overrides: dict[str, str] = {}
    tiny: list[str] = []
    for domain in sorted(summaries):
        s = summaries[domain]
        if s.episodes == 0:
            continue
        if s.episodes == 1:
            ok = allow_tiny if isinstance(allow_tiny, bool) else bool(allow_tiny.get(domain, False))
            if not ok:
                file, src = (origin or {}).get(domain, (None, None))
                raise RemixError(file, f"sources[{src}].allow_tiny_domains" if src else "allow_tiny_domains",
                                 f"domain {domain!r} has only one episode, so it cannot have both train and val",
                                 "add episodes, merge it into another domain with domain_groups, "
                                 "or set allow_tiny_domains = true (it is then all-train)")
            tiny.append(domain)
            if s.max_val is not None:
                overrides[s.max_val[1]] = schema.TRAIN
            continue
        want = val_floor(s.episodes, min_val if isinstance(min_val, int) else int(min_val.get(domain, 1)))
        if s.train_episodes == 0 and s.max_val is not None:
            overrides[s.max_val[1]] = schema.TRAIN
        elif s.val_episodes < want:
            for _, ep in s.train_cands[: min(want - s.val_episodes, s.train_episodes - 1)]:
                overrides[ep] = schema.VAL
    return SplitPlan(overrides, tiny)


def domain_paths(domains: Iterable[str], file: str | None = None) -> dict[str, str]:
    """Domain name -> path part `domain=<safe name>`; two names that sanitize alike are an error."""
    safe = schema.check_unique_safe_names(sorted(set(domains)), "domain", file)
    return {d: f"domain={s}" for d, s in safe.items()}
