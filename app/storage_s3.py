"""The artifact store on an S3-compatible bucket (AWS S3, MinIO, Ceph RGW, R2, …).

``BCSERVE_ARTIFACT_URL=s3://bucket/prefix`` with optional query parameters:

- ``endpoint_url=http://host:9000`` for a non-AWS service (default: AWS);
- ``region=eu-west-1`` (default: ``AWS_DEFAULT_REGION`` / the AWS config);
- ``addressing_style=path|virtual|auto`` (default ``path`` with an endpoint_url, as MinIO
  needs, else ``auto``);
- ``cache_mb=4096``: the bound of the local read cache.

Credentials come from the standard AWS chain (``AWS_ACCESS_KEY_ID`` /
``AWS_SECRET_ACCESS_KEY`` / ``AWS_SESSION_TOKEN``, ``AWS_PROFILE``, instance roles).
boto3 is an optional dependency (``pip install 'bcserve[s3]'``), imported only here.

Objects are ``prefix/ab/cd/<sha256>``. Writes are staged in a local directory and hashed
first; an existing key is never uploaded again, and S3 only ever makes complete objects
visible. Readers that need a file get a copy in a local cache, downloaded once per sha256
into a temporary name and renamed into place, so no reader ever sees a partial file.
Everything read back is checked against its sha256: an object that does not match is moved
to ``prefix/quarantine/<sha256>`` (never served); a cached copy that no longer matches is
dropped and fetched again.
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO
from urllib.parse import parse_qs, urlparse

from app.storage import (
    ArtifactStore,
    StoreUnavailable,
    check_sha256,
    hash_file,
    shard,
)

log = logging.getLogger(__name__)

DEFAULT_CACHE_MB = 4096
QUERY_KEYS = ("endpoint_url", "region", "addressing_style", "cache_mb")
_NOT_FOUND = {"404", "NoSuchKey", "NotFound"}
_KEY = "[0-9a-f]{2}/[0-9a-f]{2}/[0-9a-f]{64}"


_session_lock = threading.Lock()
_session: tuple[int, Any] | None = None


def _new_client(**kwargs: Any) -> Any:
    """An S3 client from one boto3 session per process (a session loads the service
    models once; making clients from it is not thread-safe, hence the lock)."""
    global _session
    with _session_lock:
        if _session is None or _session[0] != os.getpid():
            import boto3

            _session = (os.getpid(), boto3.session.Session())
        return _session[1].client("s3", **kwargs)


def _not_found(exc: Exception) -> bool:
    response = getattr(exc, "response", None) or {}
    return str(response.get("Error", {}).get("Code")) in _NOT_FOUND


class S3ArtifactStore(ArtifactStore):
    def __init__(
        self,
        bucket: str,
        prefix: str = "",
        *,
        staging_dir: Path,
        cache_dir: Path,
        cache_max_bytes: int = DEFAULT_CACHE_MB << 20,
        cache_grace_s: float = 60.0,
        endpoint_url: str | None = None,
        region: str | None = None,
        addressing_style: str | None = None,
    ) -> None:
        try:
            import boto3  # noqa: F401  (fail here, at start-up, not on the first request)
        except ImportError:
            raise RuntimeError(
                "BCSERVE_ARTIFACT_URL=s3://… needs boto3: install bcserve with the 's3' extra "
                "(pip install 'bcserve[s3]')"
            ) from None
        if not bucket:
            raise ValueError("BCSERVE_ARTIFACT_URL s3://bucket/prefix needs a bucket name")
        self.bucket = bucket
        self.prefix = prefix.strip("/")
        self.endpoint_url = endpoint_url or None
        self.region = region or None
        self.addressing_style = addressing_style or ("path" if endpoint_url else "auto")
        self.tmp_dir = Path(staging_dir)
        self.cache_dir = Path(cache_dir)
        self.cache_max_bytes = cache_max_bytes
        self.cache_grace_s = cache_grace_s  # a file read this recently is never evicted
        self.tmp_dir.mkdir(parents=True, exist_ok=True)
        (self.cache_dir / "tmp").mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._clients: dict[str, Any] = {}
        self._pid = os.getpid()
        self._verified = {}

    @classmethod
    def from_url(cls, url: str, data_dir: Path) -> S3ArtifactStore:
        parsed = urlparse(url)
        query = {k: v[-1] for k, v in parse_qs(parsed.query, keep_blank_values=True).items()}
        unknown = sorted(set(query) - set(QUERY_KEYS))
        if unknown:
            raise ValueError(
                f"BCSERVE_ARTIFACT_URL: unknown s3:// parameter(s) {', '.join(unknown)}; "
                f"accepted: {', '.join(QUERY_KEYS)}"
            )
        style = query.get("addressing_style")
        if style is not None and style not in ("path", "virtual", "auto"):
            raise ValueError("BCSERVE_ARTIFACT_URL: addressing_style must be path, virtual or auto")
        try:
            cache_mb = float(query.get("cache_mb", DEFAULT_CACHE_MB))
        except ValueError:
            raise ValueError("BCSERVE_ARTIFACT_URL: cache_mb must be a number of megabytes") from None
        data_dir = Path(data_dir)
        return cls(
            parsed.netloc,
            parsed.path,
            staging_dir=data_dir / "tmp",
            cache_dir=data_dir / "artifact-cache",
            cache_max_bytes=int(cache_mb * 2**20),
            endpoint_url=query.get("endpoint_url"),
            region=query.get("region"),
            addressing_style=style,
        )

    def __repr__(self) -> str:
        where = f" at {self.endpoint_url}" if self.endpoint_url else ""
        return f"S3ArtifactStore(s3://{self.bucket}/{self.prefix}{where})"

    # --- the client ---------------------------------------------------------------------

    def _client(self, kind: str = "main") -> Any:
        """A boto3 client per process (made after fork); ``probe`` fails fast, for /readyz."""
        with self._lock:
            if self._pid != os.getpid():
                self._clients, self._pid = {}, os.getpid()
            if kind not in self._clients:
                from botocore.config import Config

                probe = kind == "probe"
                checksums = {}
                if "request_checksum_calculation" in Config.OPTION_DEFAULTS:  # botocore >= 1.36
                    # S3-compatible services differ on the newer default checksums (what
                    # older botocore did anyway); every read is checked against its sha256.
                    checksums = {
                        "request_checksum_calculation": "when_required",
                        "response_checksum_validation": "when_required",
                    }
                config = Config(
                    connect_timeout=2 if probe else 10,
                    read_timeout=5 if probe else 120,
                    retries={"mode": "standard", "max_attempts": 1 if probe else 5},
                    s3={"addressing_style": self.addressing_style},
                    **checksums,
                )
                self._clients[kind] = _new_client(
                    endpoint_url=self.endpoint_url, region_name=self.region, config=config
                )
            return self._clients[kind]

    def key(self, sha256: str) -> str:
        return f"{self.prefix}/{shard(sha256)}" if self.prefix else shard(sha256)

    # --- writing ------------------------------------------------------------------------

    def put_file(self, staged: Path, sha256: str | None = None, *, keep: bool = False) -> str:
        staged = Path(staged)
        if sha256 is None:
            sha256 = hash_file(staged)
        try:
            if not self.exists(sha256):
                self._client().upload_file(
                    str(staged),
                    self.bucket,
                    self.key(sha256),
                    ExtraArgs={"ContentType": "application/octet-stream", "Metadata": {"sha256": sha256}},
                )
        except OSError:  # the local staged file (e.g. read back from a failing disk)
            raise
        except Exception as exc:  # botocore/boto3: refused, unreachable, no such bucket
            raise StoreUnavailable(f"{self!r} did not take artifact {sha256}: {exc}") from exc
        if not keep:
            staged.unlink(missing_ok=True)
        return sha256

    # --- reading ------------------------------------------------------------------------

    def exists(self, sha256: str) -> bool:
        try:
            self._client().head_object(Bucket=self.bucket, Key=self.key(sha256))
        except Exception as exc:
            if _not_found(exc):
                return False
            raise
        return True

    def _get(self, sha256: str) -> Any:
        try:
            return self._client().get_object(Bucket=self.bucket, Key=self.key(sha256))["Body"]
        except Exception as exc:
            if _not_found(exc):
                raise self._missing(sha256) from None
            raise

    def open(self, sha256: str) -> BinaryIO:
        cached = self._cached(sha256)
        if cached is not None:
            return cached.open("rb")
        return self._get(sha256)  # botocore's StreamingBody: read(), close(), a context manager

    def read_bytes(self, sha256: str) -> bytes:
        cached = self._cached(sha256)
        if cached is not None:
            data = cached.read_bytes()
            if hashlib.sha256(data).hexdigest() == sha256:
                return data
            self._drop_cached(sha256)  # the local copy went bad; the object may be fine
        with self._get(sha256) as body:
            data = body.read()
        if hashlib.sha256(data).hexdigest() != sha256:
            raise self._corrupted(sha256, "the object read back with other content")
        return data

    def _drop_cached(self, sha256: str) -> None:
        log.warning("cached copy of artifact %s does not match its sha256: fetched again", sha256)
        self._verified.pop(sha256, None)
        self._cache_path(sha256).unlink(missing_ok=True)

    def _cache_path(self, sha256: str) -> Path:
        return self.cache_dir / shard(sha256)

    def _cached(self, sha256: str) -> Path | None:
        path = self._cache_path(sha256)
        try:
            os.utime(path)  # recently used: the last to be evicted
        except FileNotFoundError:
            return None
        return path

    def local_path(self, sha256: str) -> Path:
        cached = self._cached(sha256)
        if cached is not None:
            try:
                if self._verify_file(sha256, cached):
                    return cached
            except FileNotFoundError:  # evicted meanwhile
                pass
            self._drop_cached(sha256)
        final = self._cache_path(sha256)
        fd, name = tempfile.mkstemp(dir=self.cache_dir / "tmp", prefix="fetch-")
        os.close(fd)
        partial = Path(name)
        try:
            try:
                self._client().download_file(self.bucket, self.key(sha256), str(partial))
            except Exception as exc:
                if _not_found(exc):
                    raise self._missing(sha256) from None
                raise
            if hash_file(partial) != sha256:
                raise self._corrupted(sha256, "the object downloaded with other content")
            final.parent.mkdir(parents=True, exist_ok=True)
            os.replace(partial, final)  # atomic: readers see the whole file or none
            st = final.stat()
            self._verified[sha256] = (st.st_ino, st.st_size, st.st_mtime_ns)
        finally:
            partial.unlink(missing_ok=True)
        self._evict(keep=final)
        return final

    def _evict(self, keep: Path) -> None:
        """Least recently used first, down to the bound; never ``keep`` or a file in use."""
        entries = []
        for path in self.cache_dir.glob("??/??/*"):
            try:
                st = path.stat()
            except FileNotFoundError:
                continue
            entries.append((st.st_mtime, st.st_size, path))
        total = sum(size for _, size, _ in entries)
        now = time.time()
        for mtime, size, path in sorted(entries):
            if total <= self.cache_max_bytes:
                break
            if path == keep or now - mtime < self.cache_grace_s:
                continue
            path.unlink(missing_ok=True)
            total -= size

    # --- housekeeping -------------------------------------------------------------------

    def delete(self, sha256: str) -> None:
        check_sha256(sha256)
        self._client().delete_object(Bucket=self.bucket, Key=self.key(sha256))
        self._cache_path(sha256).unlink(missing_ok=True)

    def _quarantine_key(self, sha256: str) -> str:
        check_sha256(sha256)
        return f"{self.prefix}/quarantine/{sha256}" if self.prefix else f"quarantine/{sha256}"

    def _quarantine(self, sha256: str) -> None:
        source = {"Bucket": self.bucket, "Key": self.key(sha256)}
        try:
            key = self._quarantine_key(sha256)
            self._client().copy_object(Bucket=self.bucket, Key=key, CopySource=source)
        except Exception as exc:
            if not _not_found(exc):  # else quarantined by another reader meanwhile
                raise
        self.delete(sha256)

    def is_quarantined(self, sha256: str) -> bool:
        try:
            self._client().head_object(Bucket=self.bucket, Key=self._quarantine_key(sha256))
        except Exception as exc:
            if _not_found(exc):
                return False
            raise
        return True

    def quarantined(self) -> list[str]:
        paginator = self._client().get_paginator("list_objects_v2")
        prefix = f"{self.prefix}/quarantine/" if self.prefix else "quarantine/"
        keys: list[str] = []
        for page in paginator.paginate(Bucket=self.bucket, Prefix=prefix):
            keys.extend(obj["Key"][len(prefix):] for obj in page.get("Contents", []))
        return sorted(k for k in keys if len(k) == 64)

    def _aside_key(self, token: str) -> str:
        return f"{self.prefix}/aside/{token}" if self.prefix else f"aside/{token}"

    def _set_aside(self, sha256: str) -> str | None:
        token, client = self._aside_name(sha256), self._client()
        source = {"Bucket": self.bucket, "Key": self.key(sha256)}
        try:
            client.copy_object(Bucket=self.bucket, Key=self._aside_key(token), CopySource=source)
        except Exception as exc:
            if _not_found(exc):
                return None
            raise
        self.delete(sha256)
        return token

    def _put_back(self, sha256: str, token: str) -> None:
        source = {"Bucket": self.bucket, "Key": self._aside_key(token)}
        try:
            self._client().copy_object(Bucket=self.bucket, Key=self.key(sha256), CopySource=source)
        except Exception as exc:
            if not _not_found(exc):  # else settled by a sweep meanwhile
                raise
        self._discard(token)

    def _discard(self, token: str) -> None:
        self._client().delete_object(Bucket=self.bucket, Key=self._aside_key(token))

    def _set_aside_tokens(self) -> Iterator[str]:
        paginator = self._client().get_paginator("list_objects_v2")
        prefix = self._aside_key("")
        for page in paginator.paginate(Bucket=self.bucket, Prefix=prefix):
            yield from (obj["Key"][len(prefix) :] for obj in page.get("Contents", []))

    def check(self) -> None:
        try:
            self._client("probe").head_bucket(Bucket=self.bucket)
        except Exception as exc:
            if _not_found(exc):
                raise LookupError(f"bucket {self.bucket!r} does not exist") from None
            raise
        self._check_staging()

    def _objects(self) -> Iterator[dict[str, Any]]:
        """The bucket's artifact objects (keys of the ``prefix/ab/cd/<sha256>`` form)."""
        paginator = self._client().get_paginator("list_objects_v2")
        kwargs = {"Bucket": self.bucket, **({"Prefix": f"{self.prefix}/"} if self.prefix else {})}
        own = re.compile(re.escape(f"{self.prefix}/" if self.prefix else "") + _KEY)
        for page in paginator.paginate(**kwargs):
            for obj in page.get("Contents", []):
                if own.fullmatch(obj["Key"]):
                    yield obj

    def total_bytes(self) -> int:
        return sum(obj["Size"] for obj in self._objects())

    def artifacts_older_than(self, before: float) -> Iterator[str]:
        for obj in self._objects():
            if obj["LastModified"].timestamp() < before:
                yield obj["Key"][-64:]
