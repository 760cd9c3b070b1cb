"""Content-addressed artifact store: arrays, uploads, weights and checkpoints by sha256.

Two backends share one interface (:class:`ArtifactStore`):

- :class:`LocalArtifactStore`, a directory (the default). Writes go to a temporary file
  in the same directory tree, are fsynced, then renamed into place, so a crash never
  leaves a half-written artifact under its final name.
- :class:`app.storage_s3.S3ArtifactStore`, an S3-compatible bucket (production). Uploads
  are staged in a local directory first, so the hash (and so the key) is known before
  anything is sent; an S3 PUT or multipart upload only ever creates complete objects.

Readers that need a file on disk (numpy/h5py parsing, file downloads) call
:meth:`ArtifactStore.local_path`: the stored file itself for the local store, a copy in a
bounded local cache for S3.

Every read for use is checked against the sha256 it is stored under: :meth:`ArtifactStore.read_bytes`
hashes what it read; :meth:`ArtifactStore.local_path` hashes the file once per process and
file state (its inode, size and mtime), so a cached or repeated load does not re-hash. A
mismatch moves the file aside (``quarantine/<sha256>``, never served again), is logged and
counted (``CORRUPTIONS``), and raises :class:`ArtifactCorrupted`.

Removal (:meth:`ArtifactStore.remove_unless`) sets an artifact aside before it asks whether
a row still needs it, so an upload that deduplicates onto it at that moment cannot lose it.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import tempfile
import time
import uuid
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import BinaryIO
from urllib.parse import urlparse

log = logging.getLogger(__name__)

CHUNK = 1 << 20
_HEX = frozenset("0123456789abcdef")

URL_FORMS = "a directory path, file:///path, or s3://bucket/prefix[?endpoint_url=http://host:9000&region=…]"


class ArtifactNotFound(LookupError):
    pass


class ArtifactCorrupted(Exception):
    """What was read back does not hash to the name it is stored under (it is quarantined)."""

    def __init__(self, sha256: str, detail: str = "its bytes do not hash to its name") -> None:
        super().__init__(f"artifact {sha256} is corrupted: {detail}; it was moved aside and is not served")
        self.sha256 = sha256


class StoreUnavailable(Exception):
    """The store could not take a write (S3: unreachable, no such bucket, access denied): a 503."""


CORRUPTIONS = {"detected": 0}
"""Corrupted artifacts this process found (``/metrics``: bcserve_artifacts_corrupted_total)."""


def check_sha256(sha256: str) -> str:
    """``sha256`` if it is a lowercase hex digest; otherwise ArtifactNotFound (never a path escape)."""
    if len(sha256) != 64 or not _HEX.issuperset(sha256):
        raise ArtifactNotFound(sha256)
    return sha256


def shard(sha256: str) -> str:
    """``ab/cd/<sha256>``: the relative name of an artifact in every backend."""
    check_sha256(sha256)
    return f"{sha256[:2]}/{sha256[2:4]}/{sha256}"


class ArtifactStore:
    """The interface the API and the worker use. Subclasses set ``tmp_dir`` and implement
    ``put_file``, ``exists``, ``open``, ``local_path``, ``delete``, ``check``, ``total_bytes``."""

    tmp_dir: Path
    _verified: dict[str, tuple[int, int, int]]
    """sha256 -> (inode, size, mtime_ns) of a local file already hashed and found intact."""

    # --- integrity ----------------------------------------------------------------------

    def _verify_file(self, sha256: str, path: Path) -> bool:
        """Whether ``path`` hashes to ``sha256``; hashed once per file state (inode, size, mtime)."""
        st = path.stat()
        state = (st.st_ino, st.st_size, st.st_mtime_ns)
        verified = self._verified
        if verified.get(sha256) == state:
            return True
        if hash_file(path) != sha256:
            verified.pop(sha256, None)
            return False
        verified[sha256] = state
        return True

    def _corrupted(self, sha256: str, detail: str = "its bytes do not hash to its name") -> ArtifactCorrupted:
        """Quarantine the stored artifact, log and count it; the error to raise."""
        CORRUPTIONS["detected"] += 1
        self._verified.pop(sha256, None)
        try:
            self._quarantine(sha256)
        except Exception:  # still refused: the caller raises ArtifactCorrupted either way
            log.exception("artifact %s could not be moved to quarantine", sha256)
        log.error("artifact %s is corrupted (%s): moved to quarantine", sha256, detail)
        return ArtifactCorrupted(sha256, detail)

    def _quarantine(self, sha256: str) -> None:
        """Move the stored artifact out of reach, kept for inspection."""
        raise NotImplementedError

    def is_quarantined(self, sha256: str) -> bool:
        raise NotImplementedError

    def quarantined(self) -> list[str]:
        """The sha256 of every quarantined artifact."""
        raise NotImplementedError

    def _missing(self, sha256: str) -> Exception:
        """Absent: ArtifactCorrupted if it was quarantined, else ArtifactNotFound."""
        if self.is_quarantined(sha256):
            return ArtifactCorrupted(sha256, "it failed its integrity check earlier")
        return ArtifactNotFound(sha256)

    def verify(self, sha256: str) -> None:
        """Hash the stored artifact (always, not from the memo): ArtifactNotFound if absent,
        ArtifactCorrupted (quarantined) if its bytes do not match (``bcserve fsck``)."""
        self._verified.pop(sha256, None)
        self.local_path(sha256)

    # --- writing ------------------------------------------------------------------------

    def temp_file(self) -> Path:
        """A fresh local path in the staging directory, for staging an upload."""
        self.tmp_dir.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(dir=self.tmp_dir, prefix="upload-")
        os.close(fd)
        return Path(name)

    def put_file(self, staged: Path, sha256: str | None = None, *, keep: bool = False) -> str:
        """Move a staged file into the store (hashing it unless ``sha256`` is given).

        On success the staged file is gone, unless ``keep`` (the caller then removes it);
        on failure it is left for the caller."""
        raise NotImplementedError

    def put_bytes(self, data: bytes) -> str:
        staged = self.temp_file()
        try:
            staged.write_bytes(data)
            return self.put_file(staged, hashlib.sha256(data).hexdigest())
        finally:
            staged.unlink(missing_ok=True)

    def put_chunks(self, chunks: Iterable[bytes]) -> tuple[str, int]:
        staged = self.temp_file()
        digest, size = hashlib.sha256(), 0
        try:
            with staged.open("wb") as f:
                for chunk in chunks:
                    digest.update(chunk)
                    size += len(chunk)
                    f.write(chunk)
            return self.put_file(staged, digest.hexdigest()), size
        finally:
            staged.unlink(missing_ok=True)

    # --- reading ------------------------------------------------------------------------

    def exists(self, sha256: str) -> bool:
        raise NotImplementedError

    def open(self, sha256: str) -> BinaryIO:
        """A binary file-like object to read (and close); ArtifactNotFound if absent."""
        raise NotImplementedError

    def read_bytes(self, sha256: str) -> bytes:
        """The artifact's bytes, hashed as read: ArtifactCorrupted (quarantined) on a mismatch."""
        with self.open(sha256) as f:
            data = f.read()
        if hashlib.sha256(data).hexdigest() != sha256:
            raise self._corrupted(sha256)
        return data

    def local_path(self, sha256: str) -> Path:
        """A complete local file with the artifact's bytes, to be read, never written; checked
        against its sha256 (once per file state).

        ArtifactNotFound if the store has no such artifact, ArtifactCorrupted if it does not match."""
        raise NotImplementedError

    # --- housekeeping -------------------------------------------------------------------

    def delete(self, sha256: str) -> None:
        raise NotImplementedError

    def remove_unless(self, sha256: str, needed: Callable[[], bool]) -> bool:
        """Remove an artifact unless ``needed()`` (a query: does a row name it?); True if removed.

        An upload or a collection may deduplicate onto the artifact meanwhile, committing its
        row after storing. So the artifact is set aside first and ``needed`` asked after
        that: a row committed before the question keeps the artifact (it is put back), and
        one committed after it finds the artifact gone when it checks after its commit and
        stores it again (``app.services.datasets.restore_removed``)."""
        token = self._set_aside(sha256)
        if token is None:
            return False
        if needed():
            self._put_back(sha256, token)
            return False
        self._discard(token)
        return True

    def settle_set_aside(self, needed: Callable[[str], bool], before: float) -> int:
        """Finish removals a killed process left half done (set aside before ``before``):
        put back what ``needed(sha256)``, discard the rest; returns how many were settled."""
        settled = 0
        for token in list(self._set_aside_tokens()):
            sha256, set_at_ns = token.split(".")[:2]
            if int(set_at_ns) >= before * 1e9:
                continue  # a removal in progress in another process
            if needed(sha256):
                self._put_back(sha256, token)
            else:
                self._discard(token)
            settled += 1
        return settled

    @staticmethod
    def _aside_name(sha256: str) -> str:
        """``<sha256>.<set-aside time, ns>.<unique>``: unique per removal, dated for the sweep."""
        return f"{check_sha256(sha256)}.{time.time_ns()}.{uuid.uuid4().hex}"

    def _set_aside(self, sha256: str) -> str | None:
        """Move the artifact out of reach under a fresh token; None if there is none."""
        raise NotImplementedError

    def _put_back(self, sha256: str, token: str) -> None:
        raise NotImplementedError

    def _discard(self, token: str) -> None:
        raise NotImplementedError

    def _set_aside_tokens(self) -> Iterator[str]:
        raise NotImplementedError

    def check(self) -> None:
        """Raise if the store cannot be reached or written (used by /readyz)."""
        raise NotImplementedError

    def total_bytes(self) -> int:
        raise NotImplementedError

    def artifacts_older_than(self, before: float) -> Iterator[str]:
        """The sha256 of every artifact last written before ``before`` (a Unix time)."""
        raise NotImplementedError

    def remove_temp_files_older_than(self, before: float) -> int:
        """Remove staged files last written before ``before``: what a killed process left
        (directories too: a LeRobot archive's unpacked tree, ``learning.data.lerobot``)."""
        removed = 0
        for path in self.tmp_dir.glob("*"):
            try:
                if path.stat().st_mtime >= before:
                    continue
                if path.is_dir():
                    shutil.rmtree(path)
                else:
                    path.unlink()
                removed += 1
            except FileNotFoundError:  # finished (or swept) by another process meanwhile
                pass
        return removed

    def _check_staging(self) -> None:
        probe = self.temp_file()
        probe.write_bytes(b"ok")
        probe.unlink()


class LocalArtifactStore(ArtifactStore):
    """Artifacts under ``root/ab/cd/<sha256>``; temporary files under ``root/tmp``."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.tmp_dir = self.root / "tmp"
        self.tmp_dir.mkdir(parents=True, exist_ok=True)
        self.aside_dir = self.root / "aside"
        self.quarantine_dir = self.root / "quarantine"
        self._verified = {}

    def _path(self, sha256: str) -> Path:
        return self.root / shard(sha256)

    def exists(self, sha256: str) -> bool:
        return self._path(sha256).is_file()

    def open(self, sha256: str) -> BinaryIO:
        """The stored file, unchecked (``read_bytes`` and ``local_path`` check it)."""
        try:
            return self._path(sha256).open("rb")
        except FileNotFoundError:
            raise self._missing(sha256) from None

    def local_path(self, sha256: str) -> Path:
        path = self._path(sha256)
        try:
            intact = self._verify_file(sha256, path)
        except FileNotFoundError:
            raise self._missing(sha256) from None
        if not intact:
            raise self._corrupted(sha256)
        return path

    def _quarantine(self, sha256: str) -> None:
        self.quarantine_dir.mkdir(exist_ok=True)
        try:
            os.replace(self._path(sha256), self.quarantine_dir / sha256)
        except FileNotFoundError:  # quarantined by another reader meanwhile
            pass

    def is_quarantined(self, sha256: str) -> bool:
        return (self.quarantine_dir / check_sha256(sha256)).is_file()

    def quarantined(self) -> list[str]:
        if not self.quarantine_dir.is_dir():
            return []
        return sorted(p.name for p in self.quarantine_dir.iterdir() if len(p.name) == 64)

    def put_file(self, staged: Path, sha256: str | None = None, *, keep: bool = False) -> str:
        staged = Path(staged)
        if sha256 is None:
            sha256 = hash_file(staged)
        final = self._path(sha256)
        if final.exists():
            if not keep:
                staged.unlink(missing_ok=True)
            os.utime(final)  # in use again: not an old orphan for the sweep (app.services.artifacts)
            return sha256
        final.parent.mkdir(parents=True, exist_ok=True)
        with staged.open("rb") as f:
            os.fsync(f.fileno())
        if not keep:
            os.replace(staged, final)
            return sha256
        try:
            os.link(staged, final)  # the same bytes under both names, no copy
        except FileExistsError:  # stored by another process meanwhile
            os.utime(final)
        return sha256

    def delete(self, sha256: str) -> None:
        self._path(sha256).unlink(missing_ok=True)

    def _set_aside(self, sha256: str) -> str | None:
        self.aside_dir.mkdir(exist_ok=True)
        token = self._aside_name(sha256)
        try:
            os.replace(self._path(sha256), self.aside_dir / token)
        except FileNotFoundError:
            return None
        return token

    def _put_back(self, sha256: str, token: str) -> None:
        try:
            os.replace(self.aside_dir / token, self._path(sha256))  # same bytes if stored again
        except FileNotFoundError:  # settled by a sweep meanwhile
            pass

    def _discard(self, token: str) -> None:
        (self.aside_dir / token).unlink(missing_ok=True)

    def _set_aside_tokens(self) -> Iterator[str]:
        if self.aside_dir.is_dir():
            yield from (p.name for p in self.aside_dir.iterdir())

    def check(self) -> None:
        self._check_staging()

    def total_bytes(self) -> int:
        return sum(p.stat().st_size for p in self.root.glob("??/??/*") if p.is_file())

    def artifacts_older_than(self, before: float) -> Iterator[str]:
        for path in self.root.glob("??/??/*"):
            try:
                if len(path.name) == 64 and _HEX.issuperset(path.name) and path.stat().st_mtime < before:
                    yield path.name
            except FileNotFoundError:
                pass


def hash_file(path: Path) -> str:
    digest = hashlib.sha256()
    with Path(path).open("rb") as f:
        while chunk := f.read(CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def _default_data_dir() -> Path:
    # Settings' own default, read the same way; used when the caller does not pass data_dir.
    return Path(os.environ.get("BCSERVE_DATA_DIR") or "./var").resolve()


def open_store(url: str, data_dir: Path | None = None) -> ArtifactStore:
    """The store named by ``BCSERVE_ARTIFACT_URL``.

    - a plain path or ``file:///path``: a :class:`LocalArtifactStore` there;
    - ``s3://bucket/prefix?endpoint_url=…&region=…``: an S3-compatible bucket, with its
      staging directory under ``data_dir/tmp`` and its read cache under
      ``data_dir/artifact-cache`` (``data_dir`` defaults to ``BCSERVE_DATA_DIR`` or ./var).
    """
    parsed = urlparse(url)
    if parsed.scheme in ("", "file"):
        return LocalArtifactStore(Path(parsed.netloc + parsed.path if parsed.scheme else url))
    if parsed.scheme == "s3":
        from app.storage_s3 import S3ArtifactStore

        return S3ArtifactStore.from_url(url, Path(data_dir) if data_dir else _default_data_dir())
    raise ValueError(f"BCSERVE_ARTIFACT_URL scheme {parsed.scheme!r} is not supported; use {URL_FORMS}")
