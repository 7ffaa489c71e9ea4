"""Is a file still what was written? Verify files against their recorded digest before a stage trusts them.

Two records are used:

- a digest sidecar `<file>.sha256` (checkpoints: written just before the file, see
  remix_core.train_utils.save_checkpoint), checked on every load;
- a manifest's {relative path: digest} (the ingest manifest lists every part file of the steps
  table) plus a fingerprint stamp `ingest/fingerprints.json` ({path: {digest, fingerprint}}, with
  the fingerprint = size + mtime, or size + ETag on object stores) written right after the files.

A digest names its algorithm (io.digest_algorithm): the steps table's part files get XXH3-128
("xxh3-128:<hex>"; "blake3:<hex>" in records of the BLAKE3 era), everything else and every record
written before BLAKE3 a bare sha256 hex; a check hashes with the recorded digest's algorithm, so old manifests and stamps still verify.

Hashing every part file on every plan costs a full read of the data, so the default check is
cheap: a file whose fingerprint still equals the stamp's (and whose stamped digest is the
manifest's) is trusted without reading it; only a file whose size/mtime/ETag changed (or that has
no stamp) is hashed. `verify="full"` (or REMIX_VERIFY=full in the environment) hashes every file.
The cheap check misses an edit that restores size and mtime exactly (deliberate tampering); use
"full" where that matters.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any, Literal

from remix_core.runtime import io
from remix_core.runtime.errors import RemixError

DIGEST_SUFFIX = ".sha256"
FINGERPRINTS_FILE = "fingerprints.json"
Verify = Literal["fingerprint", "full"]


class IntegrityError(RemixError):
    """A file's bytes do not match the sha256 recorded for it (truncated, altered or replaced)."""


def default_verify() -> Verify:
    v = os.environ.get("REMIX_VERIFY", "fingerprint").strip().lower()
    if v not in ("fingerprint", "full"):
        raise RemixError(None, "REMIX_VERIFY", f"unknown verify mode {v!r}", 'set REMIX_VERIFY to "fingerprint" or "full"')
    return v  # type: ignore[return-value]


# --- one file, one digest -------------------------------------------------------------------


def digest_uri(uri: str) -> str:
    return str(uri) + DIGEST_SUFFIX


def write_digest(uri: str, sha256: str) -> str:
    """Record `sha256` as the digest of `uri` (atomically, in `<uri>.sha256`); returns the sidecar URI."""
    side = digest_uri(uri)
    io.write_bytes(side, (sha256 + "\n").encode())
    return side


def read_digest(uri: str) -> str | None:
    """The recorded sha256 of `uri`, or None when it has no sidecar."""
    side = digest_uri(uri)
    if not io.exists(side):
        return None
    text = io.read_bytes(side).decode(errors="replace").strip()
    return text.split()[0] if text else ""


def verify_bytes(uri: str, data: bytes, expected: str | None, fix: str | None = None) -> None:
    """Raise IntegrityError when `data` (the bytes read from `uri`) does not hash to `expected`
    (None: nothing recorded, nothing to check)."""
    if expected is None:
        return
    got = io.digest_bytes(data, like=expected or None)
    if got != expected:
        raise IntegrityError(uri, "sha256", f"content digest {got[:12]} does not match the recorded {expected[:12] or '(empty)'} "
                             f"({len(data)} bytes: truncated or altered)", fix or "delete it and re-run the stage that wrote it")


def verify_file(uri: str, expected: str | None = None, fix: str | None = None) -> str:
    """Check a file against `expected` (default: its `.sha256` sidecar); returns its digest.
    A missing file is an IntegrityError too (the record says it should be there)."""
    exp = read_digest(uri) if expected is None else expected
    if not io.exists(uri):
        raise IntegrityError(uri, None, "file is missing", fix or "re-run the stage that wrote it")
    data = io.read_bytes(uri)
    verify_bytes(uri, data, exp, fix)
    return io.digest_bytes(data, like=exp or None)


# --- a manifest's files ---------------------------------------------------------------------


def fingerprints_uri(folder_uri: str) -> str:
    return io.join(folder_uri, FINGERPRINTS_FILE)


def record_fingerprints(output_uri: str, files: Mapping[str, str], folder: str) -> str:
    """Stamp the current fingerprint of each listed file ({path relative to output: sha256}) in
    `<output>/<folder>/fingerprints.json`; call it right after the files were written."""
    stamp = {p: {"digest": sha, "fingerprint": io.fingerprint(io.join(output_uri, p))} for p, sha in sorted(files.items())}
    uri = fingerprints_uri(io.join(output_uri, folder))
    io.write_json(uri, {"version": 1, "files": stamp})
    return uri


def load_stamp(output_uri: str, folder: str) -> dict[str, Any]:
    """The fingerprint stamp of `<output>/<folder>` ({} when absent or unreadable)."""
    uri = fingerprints_uri(io.join(output_uri, folder))
    try:
        return dict(io.read_json(uri).get("files", {})) if io.exists(uri) else {}
    except ValueError:  # a damaged stamp only costs the cheap path
        return {}


def damaged_files(output_uri: str, files: Mapping[str, str], folder: str, verify: Verify | None = None,
                  stamp: Mapping[str, Any] | None = None) -> dict[str, str]:
    """{path: why} for the listed files ({path relative to output: sha256}) that are missing or whose
    content no longer matches; see the module docstring for the cheap (fingerprint) check.
    `stamp`: a preloaded `load_stamp` (to check many shards with one read)."""
    mode = verify or default_verify()
    if mode == "fingerprint":
        stamp = load_stamp(output_uri, folder) if stamp is None else stamp
    else:
        stamp = {}
    bad: dict[str, str] = {}
    for path, sha in sorted(files.items()):
        uri = io.join(output_uri, path)
        if not io.exists(uri):
            bad[path] = "missing"
            continue
        rec = stamp.get(path)
        if rec and rec.get("digest", rec.get("sha256")) == sha and rec.get("fingerprint") == io.fingerprint(uri):
            continue  # unchanged since it was written and hashed (stamps before BLAKE3 say "sha256")
        got = io.digest_file(uri, like=sha)
        if got != sha:
            bad[path] = f"digest {got[:19]} is not the recorded {sha[:19]}"
    return bad


def verify_files(output_uri: str, files: Mapping[str, str], folder: str, stage: str,
                 verify: Verify | None = None) -> None:
    """Raise one IntegrityError naming the first damaged file (and how many) before `stage` reads them."""
    bad = damaged_files(output_uri, files, folder, verify)
    if bad:
        path, why = next(iter(bad.items()))
        more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
        raise IntegrityError(io.join(output_uri, path), "sha256", f"{why}{more}: the {stage} stage will not read it",
                             f"re-run the flow: the {folder} stage re-reads what wrote a damaged file")


def ingest_files(ingest_manifest: Mapping[str, Any]) -> dict[str, str]:
    """{path: digest} of the steps-table part files, from the ingest manifest (core or task form)."""
    if "files" in ingest_manifest and isinstance(ingest_manifest["files"], Mapping):
        return dict(ingest_manifest["files"])
    return {f["path"]: part_digest(f) for s in ingest_manifest.get("shards", []) for f in s["files"]}


def part_digest(part: Mapping[str, Any]) -> str:
    """A manifest part file's recorded digest: "digest" ("xxh3-128:<hex>", or "blake3:<hex>" before),
    or "sha256" (bare hex) in manifests written before BLAKE3; all verify, so their caches still hit."""
    return part["digest"] if "digest" in part else part["sha256"]


def verify_ingest(output_uri: str, ingest_manifest: Mapping[str, Any], stage: str, verify: Verify | None = None) -> None:
    """A later stage's check of the steps table it is about to read."""
    verify_files(output_uri, ingest_files(ingest_manifest), "ingest", stage, verify)
