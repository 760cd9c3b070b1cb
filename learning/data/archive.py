"""Unpack an uploaded .tar, .tar.gz or .zip into a staging directory, refusing anything unsafe.

Only regular files and directories are unpacked, each under the destination (no absolute
names, no ``..``, no links or devices), one at a time and streamed, within bounds on the
number of members, their total size and the compression ratio (archive bombs).
"""

from __future__ import annotations

import gzip
import lzma
import shutil
import stat
import tarfile
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import IO

from learning.data.errors import DataError, DataTooLarge

COPY_BYTES = 1 << 20


@dataclass(frozen=True)
class ArchiveLimits:
    """Bounds on what an archive may unpack to."""

    max_bytes: int = 8 << 30
    """Total uncompressed size of the members (callers derive it from the upload limit)."""
    max_members: int = 100_000
    """Number of members, directories included."""
    max_ratio: float = 200.0
    """Uncompressed bytes per compressed byte, checked once past ``ratio_floor`` bytes."""
    ratio_floor: int = 16 << 20


_ARCHIVE_ERRORS = (
    tarfile.TarError, zipfile.BadZipFile, zlib.error, lzma.LZMAError, gzip.BadGzipFile, EOFError,
    OSError, NotImplementedError, RuntimeError, UnicodeDecodeError,
)  # fmt: skip


def is_tar(path: str | Path) -> bool:
    """A tar, or a gzip-compressed tar (read far enough to see the first header's magic)."""
    with open(path, "rb") as f:
        head = f.read(2)
    try:
        opener = gzip.open if head == b"\x1f\x8b" else open
        with opener(path, "rb") as f:
            block = f.read(512)
    except _ARCHIVE_ERRORS:
        return False
    return len(block) == 512 and block[257:262] == b"ustar"


def extract(path: str | Path, dest: Path, limits: ArchiveLimits) -> None:
    """Unpack ``path`` (tar, tar.gz or zip) into the empty directory ``dest``."""
    budget = _Budget(limits, Path(path).stat().st_size)
    try:
        if zipfile.is_zipfile(path):
            _extract_zip(Path(path), dest, budget)
        else:
            _extract_tar(Path(path), dest, budget)
    except DataError:
        raise
    except _ARCHIVE_ERRORS as err:
        raise DataError("file", f"is not a readable archive ({err}); is it truncated?") from err


class _Budget:
    def __init__(self, limits: ArchiveLimits, archive_bytes: int) -> None:
        self.limits, self.archive_bytes = limits, archive_bytes
        self.members = 0
        self.total = 0

    def member(self, name: str) -> None:
        self.members += 1
        if self.members > self.limits.max_members:
            raise DataTooLarge("file", f"has over {self.limits.max_members} members (an archive bomb?)")

    def add(self, name: str, count: int, consumed: int) -> None:
        """``count`` more bytes of ``name`` unpacked, ``consumed`` compressed bytes read so far."""
        self.total += count
        if self.total > self.limits.max_bytes:
            limit = self.limits.max_bytes / 2**20
            detail = f"takes the archive past {limit:g} MB unpacked (an archive bomb?)"
            raise DataTooLarge(name, detail)
        if self.total > self.limits.ratio_floor and self.total > self.limits.max_ratio * max(consumed, 1):
            detail = f"unpacks to over {self.limits.max_ratio:g} times its compressed size (an archive bomb?)"
            raise DataTooLarge(name, detail)


def member_path(dest: Path, name: str) -> Path:
    """Where a member goes: refuses absolute names, ``..``, drive letters and odd characters."""
    posix = name.replace("\\", "/")
    parts = PurePosixPath(posix).parts
    if not posix or posix.startswith("/") or "\x00" in posix or (parts and ":" in parts[0]):
        detail = "has an absolute name; members must stay inside the dataset root"
        raise DataError(f"archive member {name!r}", detail)
    if ".." in parts:
        raise DataError(f"archive member {name!r}", "escapes the dataset root with '..'")
    clean = [p for p in parts if p not in ("", ".")]
    return dest.joinpath(*clean) if clean else dest


def _write_member(
    target: Path, source: IO[bytes], name: str, budget: _Budget, consumed: Callable[[], int]
) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    try:
        out = target.open("xb")
    except FileExistsError:
        raise DataError(f"archive member {name!r}", "appears twice in the archive") from None
    except (IsADirectoryError, NotADirectoryError):
        raise DataError(f"archive member {name!r}", "clashes with a directory of the same name") from None
    with out:
        while chunk := source.read(COPY_BYTES):
            budget.add(f"archive member {name!r}", len(chunk), consumed())
            out.write(chunk)


def _extract_tar(path: Path, dest: Path, budget: _Budget) -> None:
    with open(path, "rb") as raw, tarfile.open(fileobj=raw, mode="r|*") as archive:
        for member in archive:  # a stream: one member at a time, in order
            budget.member(member.name)
            where = f"archive member {member.name!r}"
            target = member_path(dest, member.name)
            if member.isdir():
                target.mkdir(parents=True, exist_ok=True)
                continue
            if not member.isreg():
                kind = "a link" if member.issym() or member.islnk() else "a device, FIFO or special file"
                raise DataError(where, f"is {kind}; only regular files and directories are accepted")
            source = archive.extractfile(member)
            assert source is not None
            _write_member(target, source, member.name, budget, raw.tell)


def _extract_zip(path: Path, dest: Path, budget: _Budget) -> None:
    with zipfile.ZipFile(path) as archive:
        infos = archive.infolist()
        if len(infos) > budget.limits.max_members:
            raise DataTooLarge("file", f"has {len(infos)} members; at most {budget.limits.max_members}")
        for info in infos:
            budget.member(info.filename)
            where = f"archive member {info.filename!r}"
            target = member_path(dest, info.filename)
            mode = info.external_attr >> 16
            if info.is_dir():
                target.mkdir(parents=True, exist_ok=True)
                continue
            if mode and not stat.S_ISREG(mode):
                kind = "a link" if stat.S_ISLNK(mode) else "a device, FIFO or special file"
                raise DataError(where, f"is {kind}; only regular files and directories are accepted")
            if info.flag_bits & 0x1:
                raise DataError(where, "is encrypted; upload an unencrypted archive")
            ratio, size = budget.limits.max_ratio, info.file_size
            if size > budget.limits.ratio_floor and size > ratio * max(info.compress_size, 1):
                detail = f"unpacks to over {ratio:g} times its compressed size (an archive bomb?)"
                raise DataTooLarge(where, detail)
            with archive.open(info) as source:  # it stops at the declared size (then a CRC error)
                _write_member(target, source, info.filename, budget, lambda: budget.archive_bytes)


def dataset_root(dest: Path, marker: str = "meta/info.json") -> Path:
    """The unpacked folder holding ``marker``: ``dest`` itself or its one top-level folder."""
    if (dest / marker).is_file():
        return dest
    entries = [p for p in dest.iterdir() if not p.name.startswith(".") and p.name != "__MACOSX"]
    if len(entries) == 1 and entries[0].is_dir() and (entries[0] / marker).is_file():
        return entries[0]
    raise DataError(
        marker,
        "is missing: a LeRobotDataset archive holds meta/info.json at its root or in one top-level folder",
    )


def remove_tree(path: Path) -> None:
    shutil.rmtree(path, ignore_errors=True)
