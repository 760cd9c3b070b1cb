"""Storage faults for tests: a small tmpfs (a disk that fills), filling it, flipping a byte."""

from __future__ import annotations

import os
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest


@contextmanager
def tmpfs(directory: Path, size_mb: int = 8) -> Iterator[Path]:
    """``directory`` as a fresh tmpfs of ``size_mb``; the test is skipped where it cannot be mounted."""
    directory.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "tmpfs", str(directory)],
        capture_output=True, text=True,
    )
    if done.returncode != 0:
        pytest.skip(f"a tmpfs cannot be mounted here (needs root): {done.stderr.strip() or done.returncode}")
    try:
        yield directory
    finally:
        subprocess.run(["umount", "-l", str(directory)], check=False)


def free(directory: Path) -> int:
    st = os.statvfs(directory)
    return st.f_bavail * st.f_frsize


def fill(directory: Path, leave: int = 0, name: str = "filler") -> Path:
    """Write a file taking ``directory``'s filesystem down to about ``leave`` bytes free."""
    path = directory / name
    with path.open("ab") as f:
        block = b"\0" * 65536
        try:
            while free(directory) - len(block) >= leave:
                f.write(block)
                f.flush()
            rest = free(directory) - leave
            if rest > 0:
                f.write(b"\0" * rest)
                f.flush()
        except OSError:  # full: as full as it gets
            pass
    return path


def flip_byte(path: Path, offset: int | None = None) -> None:
    """Change one byte of ``path`` in place (the middle one by default)."""
    size = path.stat().st_size
    offset = size // 2 if offset is None else offset
    with path.open("r+b") as f:
        f.seek(offset)
        byte = f.read(1)
        f.seek(offset)
        f.write(bytes([byte[0] ^ 0x40]))
