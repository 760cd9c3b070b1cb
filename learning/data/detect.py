"""Name a demonstration file's format from its content, not its file name."""

from __future__ import annotations

import codecs
import zipfile
from pathlib import Path
from typing import IO

from learning.data.archive import is_tar
from learning.data.formats import DataError, open_binary
from learning.data.hdf5 import hdf5_layout

_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
_FORMAT_HINTS = (
    (b"\x93NUMPY", "a single .npy array; bundle the arrays into an .npz with numpy.savez"),
    (b"\x80", "a Python pickle, which is never loaded; save arrays with numpy.savez"),
    (b"\x1f\x8b", "gzip-compressed but not a .tar.gz; upload the file uncompressed"),
    (b"[", "a JSON array; use JSON Lines (one episode object per line) or POST JSON episodes"),
)


def detect_format(path: str | Path) -> str:
    """Name the format from the file's content: npz, minari, robomimic, jsonl or lerobot (a .tar,
    .tar.gz or .zip of a dataset root; a zip holding .npy members is an npz)."""
    with open_binary(path) as f:
        head = f.read(8)
        if head.startswith((b"PK\x03\x04", b"PK\x05\x06")):
            return "npz" if _holds_npy(path) else "lerobot"
        if _has_hdf5_signature(f):
            return hdf5_layout(path)
        first = _first_content_byte(f)
    if first == b"{":
        return "jsonl"
    if is_tar(path):
        return "lerobot"
    if not first:
        raise DataError("file", "is empty")
    hint = next((text for magic, text in _FORMAT_HINTS if head.startswith(magic)), None)
    raise DataError(
        "file",
        "unrecognised format"
        + (f": it looks like {hint}" if hint else "")
        + ". Accepted: .npz (numpy.savez), HDF5 in the Minari or robomimic layout, JSON Lines, a"
        " LeRobotDataset as one .tar, .tar.gz or .zip",
    )


def _holds_npy(path: str | Path) -> bool:
    """A zip with .npy members (or none at all, or unreadable: the npz reader says why)."""
    try:
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
    except (zipfile.BadZipFile, OSError, ValueError, NotImplementedError):
        return True
    return not names or any(name.endswith(".npy") for name in names)


def _has_hdf5_signature(f: IO[bytes]) -> bool:
    """HDF5 puts its signature at 0 or, after a user block, at 512, 1024, 2048, ..."""
    for offset in (0, 512, 1024, 2048, 4096, 8192):
        f.seek(offset)
        if f.read(8) == _HDF5_SIGNATURE:
            return True
    return False


def _first_content_byte(f: IO[bytes]) -> bytes:
    f.seek(0)
    block = f.read(1 << 16).removeprefix(codecs.BOM_UTF8)
    while block:
        stripped = block.lstrip()
        if stripped:
            return stripped[:1]
        block = f.read(1 << 16)
    return b""
