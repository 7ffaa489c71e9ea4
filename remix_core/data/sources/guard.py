"""One guard at the reader boundary: any failure while listing, fingerprinting or reading a source
(a corrupt, truncated or foreign file, an undecodable video, missing credentials) becomes one
RemixError naming the file, with a fix. Readers raise RemixError themselves where they know more;
this catches the rest (h5py's OSError, pyarrow's ArrowInvalid, botocore's NoCredentialsError, ...).

Transient storage faults (dropped connections, 5xx, SlowDown) pass through unchanged: the Prefect
tasks retry them, and remix_core.runtime.io turns the ones that persist into their own one-line error.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

from remix_core.runtime import io
from remix_core.runtime.config import Format, SourceConfig
from remix_core.runtime.errors import RemixError
from remix_core.data.sources.base import Episode, Shard, SourceReader

KIND = {Format.RLDS: "RLDS TFRecord", Format.ROBOMIMIC: "robomimic HDF5", Format.LEROBOT: "LeRobot dataset",
        Format.PARQUET: "Parquet"}
_AUTH_NAMES = {"NoCredentialsError", "PartialCredentialsError", "CredentialRetrievalError", "NoAuthTokenError",
               "UnauthorizedSSOTokenError", "TokenRetrievalError", "InvalidConfigError", "ProfileNotFound",
               "DefaultCredentialsError", "RefreshError", "ClientAuthenticationError"}
_AUTH_CODES = {"AccessDenied", "InvalidAccessKeyId", "SignatureDoesNotMatch", "ExpiredToken", "InvalidToken",
               "AllAccessDisabled", "AuthorizationHeaderMalformed", "403"}
CREDENTIALS_FIX = ("set credentials that may read it: AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY or AWS_PROFILE "
                   "(S3), or the store's own")


def is_auth_error(exc: BaseException) -> bool:
    """Missing, wrong or expired credentials, or access denied (anywhere in the cause chain)."""
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, PermissionError) or any(c.__name__ in _AUTH_NAMES for c in type(e).__mro__):
            return True
        resp = getattr(e, "response", None)
        if isinstance(resp, dict):
            code = str((resp.get("Error") or {}).get("Code"))
            status = (resp.get("ResponseMetadata") or {}).get("HTTPStatusCode")
            if code in _AUTH_CODES or status == 403:
                return True
        e = e.__cause__ or e.__context__
    return False


def source_error(uri: str, exc: BaseException, fmt: Format | str | None = None) -> RemixError:
    """The one-line error for a failure on a source file: names the file, says what failed, and the fix."""
    named = getattr(exc, "filename", None)
    file = named if isinstance(named, str) and named and "://" not in uri else uri
    text = str(exc).splitlines()[0][:200] if str(exc) else ""
    what = io.redact(f"{type(exc).__name__}{': ' + text if text else ''}")
    if is_auth_error(exc):
        return RemixError(io.redact(file), None, f"cannot be read with the current credentials ({what})", CREDENTIALS_FIX)
    if isinstance(exc, FileNotFoundError):
        return RemixError(io.redact(file), None, f"not found ({what})", "check the source uri (was it moved or removed?)")
    kind = KIND.get(Format(fmt), str(fmt)) if fmt is not None else "source"
    return RemixError(io.redact(file), None, f"cannot be read ({what})",
                      f"check that it is a complete {kind} file (copy or download it again)")


@contextlib.contextmanager
def guarding(uri: str, fmt: Format | str | None = None) -> Iterator[None]:
    """Inside: any exception but a RemixError or a transient storage fault becomes `source_error`."""
    try:
        yield
    except RemixError:
        raise
    except Exception as e:  # noqa: BLE001 - every failure on a source becomes one line naming it
        if io.is_transient(e):
            raise
        raise source_error(uri, e, fmt) from e


class GuardedReader:
    """A SourceReader whose every call (including each step of read_shard's stream) is guarded."""

    def __init__(self, inner: SourceReader, fmt: Format | str):
        self.inner = inner
        self.fmt = Format(fmt)

    def list_shards(self, cfg: SourceConfig) -> list[Shard]:
        with guarding(cfg.uri, self.fmt):
            return self.inner.list_shards(cfg)

    def available_keys(self, cfg: SourceConfig) -> dict[str, list[str]]:
        with guarding(cfg.uri, self.fmt):
            return self.inner.available_keys(cfg)

    def read_shard(self, cfg: SourceConfig, shard: Shard) -> Iterator[Episode]:
        with guarding(shard.uri, self.fmt):
            it = iter(self.inner.read_shard(cfg, shard))
        try:
            while True:
                try:  # guarding() inline: a context manager a step cost ~2 us an episode
                    ep = next(it)
                except StopIteration:
                    return
                except RemixError:
                    raise
                except Exception as e:  # noqa: BLE001 - as guarding()
                    if io.is_transient(e):
                        raise
                    raise source_error(shard.uri, e, self.fmt) from e
                yield ep
        finally:
            close = getattr(it, "close", None)
            if close is not None:
                with guarding(shard.uri, self.fmt):
                    close()


def guarded(reader: SourceReader, fmt: Format | str) -> SourceReader:
    """`reader` behind the guard (once: a guarded reader is returned as is)."""
    return reader if isinstance(reader, GuardedReader) else GuardedReader(reader, fmt)
