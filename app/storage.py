"""Content-addressed artifact store: arrays, uploads, weights and checkpoints by sha256.

Writes go to a temporary file in the same directory tree, are fsynced, then renamed into
place, so a crash never leaves a half-written artifact under its final name.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from collections.abc import Iterable
from pathlib import Path
from urllib.parse import urlparse

CHUNK = 1 << 20


class ArtifactNotFound(LookupError):
    pass


class LocalArtifactStore:
    """Artifacts under ``root/ab/cd/<sha256>``; temporary files under ``root/tmp``."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.tmp_dir = self.root / "tmp"
        self.tmp_dir.mkdir(parents=True, exist_ok=True)

    def path(self, sha256: str) -> Path:
        if len(sha256) != 64 or any(c not in "0123456789abcdef" for c in sha256):
            raise ArtifactNotFound(sha256)
        return self.root / sha256[:2] / sha256[2:4] / sha256

    def exists(self, sha256: str) -> bool:
        return self.path(sha256).is_file()

    def open(self, sha256: str):  # type: ignore[no-untyped-def]
        try:
            return self.path(sha256).open("rb")
        except FileNotFoundError:
            raise ArtifactNotFound(sha256) from None

    def read_bytes(self, sha256: str) -> bytes:
        with self.open(sha256) as f:
            return f.read()

    def temp_file(self) -> Path:
        """A fresh path in the store's own filesystem, for staging an upload."""
        fd, name = tempfile.mkstemp(dir=self.tmp_dir, prefix="upload-")
        os.close(fd)
        return Path(name)

    def put_file(self, staged: Path, sha256: str | None = None) -> str:
        """Move a staged file into the store (hashing it unless ``sha256`` is given)."""
        staged = Path(staged)
        if sha256 is None:
            sha256 = hash_file(staged)
        final = self.path(sha256)
        if final.exists():
            staged.unlink(missing_ok=True)
            return sha256
        final.parent.mkdir(parents=True, exist_ok=True)
        with staged.open("rb") as f:
            os.fsync(f.fileno())
        os.replace(staged, final)
        return sha256

    def put_bytes(self, data: bytes) -> str:
        staged = self.temp_file()
        staged.write_bytes(data)
        return self.put_file(staged, hashlib.sha256(data).hexdigest())

    def put_chunks(self, chunks: Iterable[bytes]) -> tuple[str, int]:
        staged = self.temp_file()
        digest, size = hashlib.sha256(), 0
        try:
            with staged.open("wb") as f:
                for chunk in chunks:
                    digest.update(chunk)
                    size += len(chunk)
                    f.write(chunk)
        except BaseException:
            staged.unlink(missing_ok=True)
            raise
        return self.put_file(staged, digest.hexdigest()), size

    def delete(self, sha256: str) -> None:
        self.path(sha256).unlink(missing_ok=True)

    def check(self) -> None:
        """Raise if the store cannot be written (used by /readyz)."""
        probe = self.temp_file()
        probe.write_bytes(b"ok")
        probe.unlink()

    def total_bytes(self) -> int:
        return sum(p.stat().st_size for p in self.root.glob("??/??/*") if p.is_file())


def hash_file(path: Path) -> str:
    digest = hashlib.sha256()
    with Path(path).open("rb") as f:
        while chunk := f.read(CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def open_store(url: str) -> LocalArtifactStore:
    """The store named by ``BCSERVE_ARTIFACT_URL`` (``file:///path`` or a plain path)."""
    parsed = urlparse(url)
    if parsed.scheme in ("", "file"):
        return LocalArtifactStore(Path(parsed.netloc + parsed.path if parsed.scheme else url))
    raise ValueError(f"BCSERVE_ARTIFACT_URL scheme {parsed.scheme!r} is not supported; use file:///path")


def copy_to(store: LocalArtifactStore, sha256: str, dest: Path) -> None:
    with store.open(sha256) as src, Path(dest).open("wb") as out:
        shutil.copyfileobj(src, out, CHUNK)
