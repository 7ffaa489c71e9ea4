"""fsspec helpers: atomic writes, digests and fingerprints on any URI (local paths, s3://)."""

from __future__ import annotations

import contextlib
import errno
import functools
import hashlib
import io
import json
import logging
import os
import re
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, TypeVar

import fsspec
from fsspec.core import url_to_fs

from remix_core.runtime.schema import POINTER_FILE, VERSION_PREFIX


def fs_path(uri: str) -> tuple[fsspec.AbstractFileSystem, str]:
    """The filesystem and in-filesystem path of a URI; local paths are made absolute.

    Object stores: the listing cache of the path (and its parents) is dropped, so an object that
    landed since the last look (a new shard) is seen; fsspec caches filesystem instances per process.
    """
    s = str(uri)
    if _plain_path(s):  # what fsspec reads as a local path, without its URL parsing (~15 us a call)
        return _local_fs(), os.path.abspath(os.path.expanduser(s) if s.startswith("~") else s)
    fs, path = url_to_fs(s)
    if fs.protocol in ("file", ("file", "local")) or "file" in (fs.protocol if isinstance(fs.protocol, tuple) else (fs.protocol,)):
        path = os.path.abspath(path)
    else:
        fs.invalidate_cache(path)
    return fs, path


def redact(text: str) -> str:
    """No secret in a message: credentials in a URL, and the secret values in the environment."""
    text = re.sub(r"://([^:/@]+):([^@/]+)@", r"://\1:***@", str(text))
    for var in ("AWS_SECRET_ACCESS_KEY", "AWS_SESSION_TOKEN"):
        v = os.environ.get(var)
        if v and len(v) >= 4:
            text = text.replace(v, "***")
    return text


# --- transient faults -----------------------------------------------------------------------
# Object stores drop connections and answer 5xx / SlowDown now and then. Idempotent operations
# (reads, listings, info, whole-object writes of our atomic files) are retried with bounded
# exponential backoff; a denied or missing object (403/404) never is. When the tries run out, or
# a non-idempotent operation (a streamed write inside `atomic_open`) hits a transient fault, one
# RemixError names the URI. s3fs/botocore retry a little on their own first; these tries come on top.

RETRY_ATTEMPTS = 5  # tries in all, per operation
RETRY_BASE_DELAY = 0.2  # seconds; doubled each try
RETRY_MAX_DELAY = 5.0

_log = logging.getLogger("remix.io")
_T = TypeVar("_T")
_PERMANENT = (PermissionError, FileNotFoundError, FileExistsError, IsADirectoryError, NotADirectoryError)
_TRANSIENT_NAMES = {"EndpointConnectionError", "ConnectionClosedError", "ReadTimeoutError", "ConnectTimeoutError",
                    "HTTPClientError", "ClientPayloadError", "ServerDisconnectedError", "ClientOSError",
                    "IncompleteRead", "ResponseParserError", "FSTimeoutError", "ProxyConnectionError",
                    "ClientConnectorError", "ServerTimeoutError"}
_TRANSIENT_CODES = {"SlowDown", "ServiceUnavailable", "InternalError", "RequestTimeout", "RequestTimeoutException",
                    "Throttling", "ThrottlingException", "RequestLimitExceeded", "500", "502", "503", "504"}
_TRANSIENT_ERRNOS = {errno.EBUSY, errno.ETIMEDOUT, errno.ECONNRESET, errno.ECONNABORTED, errno.ECONNREFUSED,
                     errno.EPIPE, getattr(errno, "EREMOTEIO", 121)}


def is_transient(exc: BaseException) -> bool:
    """A fault worth another try: a dropped/refused/timed-out connection, 5xx or SlowDown.
    Never a denied or missing object, never bad data (RemixError)."""
    from remix_core.runtime.errors import RemixError

    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, (RemixError, *_PERMANENT)):
            return False
        if isinstance(e, (ConnectionError, TimeoutError)):
            return True
        if any(c.__name__ in _TRANSIENT_NAMES for c in type(e).__mro__):
            return True
        resp = getattr(e, "response", None)
        if isinstance(resp, dict):
            err = resp.get("Error") or {}
            status = (resp.get("ResponseMetadata") or {}).get("HTTPStatusCode")
            if str(err.get("Code")) in _TRANSIENT_CODES or (isinstance(status, int) and status >= 500):
                return True
            if str(err.get("Code")) or status:
                return False  # another answer from the server (403, 404, 400...): permanent
        if isinstance(e, OSError) and e.errno in _TRANSIENT_ERRNOS and not is_local_error(e):
            return True
        e = e.__cause__ or e.__context__
    return False


def is_local_error(e: OSError) -> bool:
    """A local file error (it names a filename): local I/O is not retried."""
    return bool(getattr(e, "filename", None)) and not str(e.filename).startswith(("s3:", "gs:", "http"))


def _unavailable(uri: str, exc: BaseException, tries: int) -> Exception:
    from remix_core.runtime.errors import RemixError

    msg = redact(str(exc).splitlines()[0][:200] if str(exc) else "")
    return RemixError(redact(uri), None, f"storage unavailable after {tries} tr{'y' if tries == 1 else 'ies'} "
                      f"({type(exc).__name__}{': ' + msg if msg else ''})",
                      "check the endpoint and the network, then re-run (finished stages are cached)")


def retrying(uri: str, fn: Callable[[], _T], attempts: int | None = None) -> _T:
    """Call an idempotent `fn` with bounded exponential backoff on transient faults."""
    n = max(1, RETRY_ATTEMPTS if attempts is None else attempts)
    for i in range(n):
        try:
            return fn()
        except BaseException as e:  # noqa: BLE001 - classified, re-raised
            if not is_transient(e):
                raise
            if i == n - 1:
                raise _unavailable(uri, e, n) from None
            delay = min(RETRY_MAX_DELAY, RETRY_BASE_DELAY * (2 ** i))
            _log.warning("remix: transient storage fault on %s (%s), retry %d/%d in %.1fs",
                         redact(uri), type(e).__name__, i + 1, n - 1, delay)
            _invalidate(uri)
            time.sleep(delay)
    raise AssertionError("unreachable")  # pragma: no cover


def _invalidate(uri: str) -> None:
    with contextlib.suppress(Exception):
        fs, path = url_to_fs(str(uri))
        fs.invalidate_cache(path)


@contextlib.contextmanager
def _access(uri: str) -> Iterator[None]:
    """Denied access (wrong credentials, no permission) becomes one RemixError naming the URI."""
    from remix_core.runtime.errors import RemixError

    try:
        yield
    except PermissionError as e:
        raise RemixError(redact(uri), None, f"access denied ({redact(str(e)) or type(e).__name__})",
                         "check the credentials (AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY or AWS_PROFILE) "
                         "and that they may read and write this location") from None


def _plain_path(s: str) -> bool:
    """No protocol and no chaining: fsspec takes it for a local path (ingest asks this ~15 times a shard)."""
    return "://" not in s and "::" not in s


@functools.cache
def _local_fs() -> fsspec.AbstractFileSystem:
    return fsspec.filesystem("file")


def is_local(uri: str) -> bool:
    if _plain_path(str(uri)):
        return True
    fs, _ = url_to_fs(str(uri))
    protos = fs.protocol if isinstance(fs.protocol, tuple) else (fs.protocol,)
    return "file" in protos or "local" in protos


def join(uri: str, *parts: str) -> str:
    out = str(uri).rstrip("/")
    for p in parts:
        out = out + "/" + str(p).strip("/")
    return out


def exists(uri: str) -> bool:
    def go() -> bool:
        fs, path = fs_path(uri)
        with _access(uri):
            return fs.exists(path)

    return retrying(uri, go)


def sha256_bytes(data: bytes | memoryview) -> str:
    return hashlib.sha256(data).hexdigest()


# Content digests say their algorithm: "xxh3-128:<hex>", "blake3:<hex>"; a bare 64-digit hex is a
# sha256 (every digest written before the others were adopted, still verified as such). The steps
# table's part files, the bulk of what is hashed, use XXH3-128: 40 GB/s on one core here against
# BLAKE3's 2.2-3.6 and sha256's 1.4 (SHA-NI): their digests detect corruption and change (cache keys,
# `remix verify`), not tampering, so a non-cryptographic 128-bit hash serves. BLAKE3 digests written
# before still verify.
SHA256, BLAKE3, XXH3 = "sha256", "blake3", "xxh3-128"
DIGEST_ALGORITHMS = (SHA256, BLAKE3, XXH3)


def digest_algorithm(digest: str) -> str:
    """The algorithm a recorded digest was made with."""
    algo, sep, _ = digest.partition(":")
    if not sep:
        return SHA256
    if algo not in DIGEST_ALGORITHMS:
        raise ValueError(f"unknown digest algorithm {algo!r} in {digest[:24]!r}; valid: {', '.join(DIGEST_ALGORITHMS)}")
    return algo


class _Hasher:
    """hashlib-like: update(), digest_text() in the recorded form of its algorithm."""

    def __init__(self, algorithm: str = SHA256):
        if algorithm == BLAKE3:
            import blake3

            self._h = blake3.blake3(max_threads=1)  # one core per worker: the runners parallelize
        elif algorithm == XXH3:
            import xxhash

            self._h = xxhash.xxh3_128()
        elif algorithm == SHA256:
            self._h = hashlib.sha256()
        else:
            raise ValueError(f"unknown digest algorithm {algorithm!r}; valid: {', '.join(DIGEST_ALGORITHMS)}")
        self.algorithm = algorithm

    def update(self, b: bytes | memoryview) -> None:
        self._h.update(b)

    def digest_text(self) -> str:
        hx = self._h.hexdigest()
        return hx if self.algorithm == SHA256 else f"{self.algorithm}:{hx}"


def digest_bytes(data: bytes | memoryview, like: str | None = None, algorithm: str = SHA256) -> str:
    """Digest of `data`, with the algorithm of the recorded digest `like` when given."""
    h = _Hasher(digest_algorithm(like) if like is not None else algorithm)
    h.update(data)
    return h.digest_text()


def digest_file(uri: str, chunk: int = 1 << 22, like: str | None = None, algorithm: str = SHA256) -> str:
    """Content digest of one file (sha256 by default; `like`: the algorithm of a recorded digest)."""
    algo = digest_algorithm(like) if like is not None else algorithm

    def go() -> str:
        fs, path = fs_path(uri)
        h = _Hasher(algo)
        with _access(uri), fs.open(path, "rb") as f:
            while True:
                b = f.read(chunk)
                if not b:
                    break
                h.update(b)
        return h.digest_text()

    return retrying(uri, go)


def fingerprint(uri: str) -> str:
    """Cheap identity of a file: size + mtime (local) or size + etag (object stores)."""
    def go() -> dict[str, Any]:
        fs, path = fs_path(uri)
        with _access(uri):
            return fs.info(path)

    info = retrying(uri, go)
    size = info.get("size")
    tag = info.get("ETag") or info.get("etag") or info.get("mtime") or info.get("LastModified") or info.get("created")
    if hasattr(tag, "isoformat"):
        tag = tag.isoformat()
    return f"{size}:{tag}"


@contextlib.contextmanager
def atomic_open(uri: str, mode: str = "wb", _wrap_transient: bool = True) -> Iterator[Any]:
    """Write to a temporary sibling, rename onto the final name only when the block succeeds.

    The block is not retried (it may stream anything): a transient fault in it is one RemixError
    naming the URI. The rename is retried (it is idempotent: a tmp already moved is done)."""
    fs, path = fs_path(uri)
    parent = path.rsplit("/", 1)[0]
    local = is_local(uri)

    def mkdir() -> None:
        with _access(uri):
            fs.makedirs(parent, exist_ok=True)

    retrying(uri, mkdir)
    tmp = f"{parent}/.tmp-{uuid.uuid4().hex}-{path.rsplit('/', 1)[-1]}"
    ok = False
    try:
        try:
            with _access(uri):
                # local: the builtin file object (fsspec's wrapper cost ~0.4 ms a part file: its open,
                # and a Python call per write)
                f = open(tmp, mode) if local else fs.open(tmp, mode)
            with f:
                yield f
        except Exception as e:  # noqa: BLE001 - classified, re-raised
            if _wrap_transient and is_transient(e):
                raise _unavailable(uri, e, 1) from None
            raise
        ok = True
    finally:
        if not ok:
            with contextlib.suppress(Exception):
                fs.rm(tmp)
    if local:
        with _access(uri):
            os.replace(tmp, path)
        return
    moved = [False]

    def rename() -> None:
        with _access(uri):
            if moved[0] and not fs.exists(tmp) and fs.exists(path):
                return  # an earlier try moved it before its answer was lost
            moved[0] = True
            fs.mv(tmp, path)

    retrying(uri, rename)


def write_bytes(uri: str, data: bytes | memoryview, *, atomic: bool = True) -> str:
    """Atomic whole-object write; retried as a whole on transient faults (it is idempotent).
    atomic=False writes the object in place, for files no reader can see until their folder is
    published (under `Staging.uri`): on an object store one PUT instead of a PUT, a copy and a delete."""
    def go() -> None:
        if atomic:
            with atomic_open(uri, "wb", _wrap_transient=False) as f:
                f.write(data)
            return
        fs, path = fs_path(uri)
        with _access(uri):
            fs.makedirs(path.rsplit("/", 1)[0], exist_ok=True)
            fs.pipe_file(path, bytes(data) if isinstance(data, memoryview) and not is_local(uri) else data)

    retrying(uri, go)
    return sha256_bytes(data)


def put_file(local_path: str, uri: str) -> None:
    """Upload one local file to `uri` as it is (one PUT, or a multipart upload that appears whole on
    completion); retried as a whole on transient faults."""
    def go() -> None:
        fs, path = fs_path(uri)
        with _access(uri):
            fs.put_file(local_path, path)

    retrying(uri, go)


def read_bytes(uri: str) -> bytes:
    def go() -> bytes:
        fs, path = fs_path(uri)
        with _access(uri), fs.open(path, "rb") as f:
            return f.read()

    return retrying(uri, go)


def write_json(uri: str, obj: Any, *, atomic: bool = True) -> str:
    """Atomically write JSON; returns the sha256 of what was written."""
    data = (json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n").encode()
    return write_bytes(uri, data, atomic=atomic)


def read_json(uri: str) -> Any:
    return json.loads(read_bytes(uri))


def _json_default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


class _HashingWriter:
    """A write-only file object for pyarrow's writers: each chunk is hashed as it goes to `f`, while
    it is still in the cache (no second pass over the file, no in-memory copy of all of it)."""

    closed = False

    def __init__(self, f: Any, algorithm: str = SHA256):
        self._f = f
        self.hasher = _Hasher(algorithm)
        self._n = 0

    def write(self, b: bytes) -> int:
        self.hasher.update(b)
        self._f.write(b)
        self._n += len(b)
        return len(b)

    def tell(self) -> int:
        return self._n

    def flush(self) -> None:
        pass


def write_parquet(uri: str, table: Any, *, atomic: bool = True, digest: str = SHA256, **kwargs: Any) -> str:
    """Atomically write a pyarrow Table as Parquet; returns the file's digest (`digest`: its algorithm).

    Local files are encoded straight into the temporary file and hashed chunk by chunk on the way
    (an in-memory copy of the file cost more than encoding it: growth copies, page faults). Object
    stores get one whole-object write from an Arrow buffer, retried on transient faults (atomic=False:
    a plain PUT, for files inside a folder that is published as a unit)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if is_local(uri):
        with atomic_open(uri, "wb") as f:
            w = _HashingWriter(f, digest)
            pq.write_table(table, w, **kwargs)
        return w.hasher.digest_text()
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, **kwargs)
    data = memoryview(sink.getvalue())
    write_bytes(uri, data, atomic=atomic)
    return digest_bytes(data, algorithm=digest)


def read_parquet(uri: str) -> Any:
    """A whole Parquet file from any URI, as a pyarrow Table."""
    import pyarrow.parquet as pq

    fs, path = fs_path(uri)
    with fs.open(path, "rb") as f:
        return pq.read_table(f)


def save_torch(uri: str, obj: Any, *, atomic: bool = True) -> str:
    """Atomically torch.save to any URI; returns the digest."""
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    return write_bytes(uri, buf.getvalue(), atomic=atomic)


def load_torch(uri: str) -> Any:
    """torch.load with weights_only=True: artifacts never run pickled code."""
    import torch

    return torch.load(io.BytesIO(read_bytes(uri)), map_location="cpu", weights_only=True)


def rm(uri: str, recursive: bool = True) -> None:
    def go() -> None:
        fs, path = fs_path(uri)
        with _access(uri):
            if fs.exists(path):
                fs.rm(path, recursive=recursive)

    retrying(uri, go)


def ls(uri: str) -> list[str]:
    """Full URIs of the entries under a folder (empty if absent)."""
    def go() -> list[str] | None:
        fs, path = fs_path(uri)
        with _access(uri):
            if not fs.exists(path):
                return None
            return fs.ls(path, detail=False)

    names = retrying(uri, go)
    if names is None:
        return []
    proto = "" if is_local(uri) else str(uri).split("://", 1)[0] + "://"
    return sorted(proto + p if proto and not p.startswith(proto) else p for p in names)


def glob(uri_pattern: str) -> list[str]:
    proto = "" if is_local(uri_pattern) else str(uri_pattern).split("://", 1)[0] + "://"

    def go() -> list[str]:
        fs, path = fs_path(uri_pattern)
        with _access(uri_pattern):
            if not is_local(uri_pattern):
                fs.invalidate_cache()  # a glob may list any folder below the pattern's root
            return fs.glob(path)

    found = retrying(uri_pattern, go)
    return sorted(proto + p for p in found)


def replace_dir(tmp: str, final: str) -> None:
    """Move a finished LOCAL folder (written under a temporary name) onto its final name, the old one
    removed: two renames, so readers see the old folder or the new one, never a half-written one.
    Object stores have no folder rename: publish folders there with `publish_dir`."""
    from remix_core.runtime.errors import RemixError

    if not is_local(tmp) or not is_local(final):
        raise RemixError(redact(final), None, "replace_dir renames local folders only",
                         "publish folders on object stores with io.publish_dir")
    _, tpath = fs_path(tmp)
    _, fpath = fs_path(final)
    os.makedirs(tpath, exist_ok=True)
    if os.path.exists(fpath):
        old = f"{fpath}.old-{uuid.uuid4().hex}"
        os.replace(fpath, old)
        os.replace(tpath, fpath)
        rm(old)
    else:
        os.replace(tpath, fpath)


# --- folders published as a unit -------------------------------------------------------------
# A local folder is written under a temporary sibling and renamed into place (replace_dir). An
# object store has no atomic folder rename (a copy is seen half-done, and a kill leaves it so), but
# a single PUT of one object is atomic. There the folder's files are written under a new version
# folder `<folder>/v-<uuid>/`, which no reader looks at, and one small pointer object
# `<folder>/CURRENT` ({"version": "v-<uuid>"}) is then PUT: readers resolve the pointer, so they
# see the old version or the new one, whole. Superseded versions are removed after (best effort;
# a kill leaves them to the next publish). Readers call `resolve_dir`; without a pointer (a local
# folder, or one written before versioning) it is the folder itself.

_VERSION_RE = re.compile(rf"{re.escape(VERSION_PREFIX)}[0-9a-f]{{32}}")


@dataclass(frozen=True)
class Staging:
    """Where a folder being published is written, and where readers find it once published."""

    uri: str  # write the folder's files under here, with atomic=False: no reader looks there before the publish
    published: str  # the folder readers resolve to after the publish (the version folder on object stores)


@contextlib.contextmanager
def publish_dir(final: str) -> Iterator[Staging]:
    """Write a folder as a unit: files go under `Staging.uri` inside the block; when the block
    succeeds the folder is published as `final` (a rename locally, a pointer PUT on object stores).
    When it fails, nothing readers see has changed and the staging files are removed (best effort)."""
    final = str(final).rstrip("/")
    if is_local(final):
        fpath = fs_path(final)[1]
        parent, name = os.path.split(fpath)
        st = Staging(os.path.join(parent, f".tmp-{name}-{uuid.uuid4().hex}"), fpath)
    else:
        version = f"{VERSION_PREFIX}{uuid.uuid4().hex}"
        st = Staging(join(final, version), join(final, version))
    try:
        yield st
    except BaseException:
        with contextlib.suppress(Exception):
            rm(st.uri)
        raise
    if is_local(final):
        replace_dir(st.uri, st.published)
        return
    version = st.uri.rsplit("/", 1)[-1]
    _put_pointer(join(final, POINTER_FILE), version)
    _drop_superseded(final, version)


def _put_pointer(uri: str, version: str) -> None:
    """One PUT of the pointer object (atomic on S3: readers get the old object or the new one);
    retried as a whole (the same bytes each time)."""
    data = (json.dumps({"version": version, "published": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
            + "\n").encode()

    def go() -> None:
        fs, path = fs_path(uri)
        with _access(uri):
            fs.pipe_file(path, data)

    retrying(uri, go)


def _drop_superseded(final: str, keep: str) -> None:
    """Remove everything under `final` but the pointer and the version it names: older versions,
    one a killed publish left half-written, files of a folder written before versioning."""
    try:
        entries = ls(final)
    except Exception as e:  # noqa: BLE001 - best effort: the publish has happened
        _log.warning("remix: could not list %s to remove superseded versions (%s)", redact(final), type(e).__name__)
        return
    for entry in entries:
        if entry.rstrip("/").rsplit("/", 1)[-1] in (POINTER_FILE, keep):
            continue
        try:
            rm(entry)
        except Exception as e:  # noqa: BLE001 - left for the next publish
            _log.warning("remix: could not remove superseded %s (%s)", redact(entry), type(e).__name__)


def is_version_name(name: str) -> bool:
    """A version folder's name (`v-` + 32 hex digits), as publish_dir writes them."""
    return bool(_VERSION_RE.fullmatch(name))


def resolve_dir(uri: str) -> str:
    """The folder a reader reads for `uri`: the version its pointer names, else `uri` itself."""
    from remix_core.runtime.errors import RemixError

    uri = str(uri).rstrip("/")
    ptr = join(uri, POINTER_FILE)
    try:
        data = read_bytes(ptr)
    except (FileNotFoundError, NotADirectoryError):
        return uri
    try:
        version = json.loads(data)["version"]
    except (ValueError, KeyError, TypeError):
        version = None
    if not isinstance(version, str) or not is_version_name(version):
        raise RemixError(redact(ptr), "version", "not a remix version pointer",
                         "re-run the stage that writes this folder (it rewrites the pointer)")
    return join(uri, version)
