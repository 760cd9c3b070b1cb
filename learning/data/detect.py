"""Name a demonstration file's format from its content, not its file name."""

from __future__ import annotations

import codecs
from pathlib import Path
from typing import IO

from learning.data.formats import DataError, open_binary
from learning.data.hdf5 import hdf5_layout

_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
_FORMAT_HINTS = (
    (b"\x93NUMPY", "a single .npy array; bundle the arrays into an .npz with numpy.savez"),
    (b"\x80", "a Python pickle, which is never loaded; save arrays with numpy.savez"),
    (b"\x1f\x8b", "gzip-compressed; upload the file uncompressed"),
    (b"[", "a JSON array; use JSON Lines (one episode object per line) or POST JSON episodes"),
)


def detect_format(path: str | Path) -> str:
    """Name the format from the file's content: npz, minari, robomimic or jsonl."""
    with open_binary(path) as f:
        head = f.read(8)
        if head.startswith((b"PK\x03\x04", b"PK\x05\x06")):
            return "npz"
        if _has_hdf5_signature(f):
            return hdf5_layout(path)
        first = _first_content_byte(f)
    if first == b"{":
        return "jsonl"
    if not first:
        raise DataError("file", "is empty")
    hint = next((text for magic, text in _FORMAT_HINTS if head.startswith(magic)), None)
    raise DataError(
        "file",
        "unrecognised format"
        + (f": it looks like {hint}" if hint else "")
        + ". Accepted: .npz (numpy.savez), HDF5 in the Minari or robomimic layout, JSON Lines",
    )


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
