"""Camera frames on disk: staged while a reader decodes them, mapped read-only afterwards.

Frames of a large dataset never sit in memory all at once. A reader writes them block by
block into a :class:`FrameFile` (an unlinked-on-finish staging file in the upload's
directory) and gets back a read-only ``mmap`` view, which the canonical writer copies
out block by block (:func:`row_blocks`, which drops the pages it has copied). Single
frames travel as PNG or JPEG (:func:`decode_image`, :func:`encode_png`).
"""

from __future__ import annotations

import io
import math
import mmap
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from learning.data.errors import DataError, DataTooLarge

MAX_FRAME_PIXELS = 4096 * 4096
"""Largest accepted frame (H x W); refuses decompression bombs before decoding."""
MAX_FRAMES_BYTES = 64 << 30
"""Largest accepted camera (T x H x W x C bytes): what one dataset may put on disk."""
BLOCK_BYTES = 1 << 22
"""Frame bytes written or copied at a time."""


def check_frame_size(field: str, height: int, width: int) -> None:
    if height < 1 or width < 1 or height * width > MAX_FRAME_PIXELS:
        raise DataTooLarge(field, f"has {height}x{width} frames; at most {MAX_FRAME_PIXELS} pixels a frame")


def check_frames_bytes(field: str, shape: tuple[int, ...]) -> None:
    if math.prod(shape) > MAX_FRAMES_BYTES:
        raise DataTooLarge(field, f"would decode to {shape}, over the {MAX_FRAMES_BYTES >> 30} GiB limit")


class FrameFile:
    """Staging for one camera's (rows, H, W, C) uint8 frames: written by row, then mapped.

    Rows may come in any order (``write``) or in order (``append``); ``finish`` checks
    every row arrived and returns a read-only mapped array (the file is unlinked at once,
    so nothing is left behind; the map keeps its data until the array is freed). Use it
    as a context manager: leaving it without ``finish`` removes the file. ``rows`` -1:
    as many rows as are appended (frames whose count is known only at the end)."""

    def __init__(self, directory: str | Path, field: str, shape: tuple[int, int, int, int]) -> None:
        check_frame_size(field, shape[1], shape[2])
        check_frames_bytes(field, shape)
        self.growing = shape[0] < 0
        if self.growing:
            shape = (MAX_FRAMES_BYTES // max(1, shape[1] * shape[2] * shape[3]), *shape[1:])
        self.field, self.shape = field, shape
        self.frame_bytes = shape[1] * shape[2] * shape[3]
        fd, name = tempfile.mkstemp(dir=directory, prefix=".frames-")
        self.fd, self.path = fd, Path(name)
        self.written = np.zeros(0 if self.growing else shape[0], bool)
        self._appended = 0
        self._pending: list[bytes] = []
        self._pending_start = 0
        self._pending_bytes = 0

    def __enter__(self) -> FrameFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def append(self, frames: np.ndarray) -> None:
        """Write (n, H, W, C) frames after the last row written by ``append``."""
        for frame in frames:
            self.write(self._appended, frame)
            self._appended += 1

    def write(self, row: int, frame: np.ndarray) -> None:
        """One (H, W, C) uint8 frame for ``row``."""
        if frame.shape != self.shape[1:]:
            raise DataError(self.field, f"row {row}: frame is {frame.shape}, expected {self.shape[1:]}")
        if self.growing:
            if row >= self.shape[0]:
                raise DataTooLarge(self.field, f"holds over {MAX_FRAMES_BYTES >> 30} GiB of frames")
            if row != self._appended:
                raise ValueError("a growing FrameFile is written by append only")
        elif not 0 <= row < self.shape[0]:
            raise DataError(self.field, f"has more frames than the {self.shape[0]} rows")
        elif self.written[row]:
            raise DataError(self.field, f"row {row} has two frames")
        if self._pending and row != self._pending_start + len(self._pending):
            self._flush()
        if not self._pending:
            self._pending_start = row
        self._pending.append(np.ascontiguousarray(frame, dtype=np.uint8).tobytes())
        self._pending_bytes += self.frame_bytes
        if not self.growing:
            self.written[row] = True
        if self._pending_bytes >= BLOCK_BYTES:
            self._flush()

    def finish(self) -> np.ndarray:
        """The frames as a read-only (rows, H, W, C) uint8 array mapped from the (unlinked) file."""
        self._flush()
        if self.growing:
            self.shape = (self._appended, *self.shape[1:])
            self.written = np.ones(self._appended, bool)
        missing = np.flatnonzero(~self.written)
        if missing.size:
            detail = f"has no frame for row {int(missing[0])} ({missing.size} rows lack one)"
            raise DataError(self.field, detail)
        try:
            frames = map_array(self.fd, 0, self.shape, np.dtype(np.uint8))
        finally:
            self.close()
        return frames

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1
        self.path.unlink(missing_ok=True)

    def _flush(self) -> None:
        if not self._pending:
            return
        data = b"".join(self._pending)
        offset = self._pending_start * self.frame_bytes
        while data:
            written = os.pwrite(self.fd, data, offset)
            data, offset = data[written:], offset + written
        self._pending, self._pending_bytes = [], 0


def map_array(source: int | str | Path, offset: int, shape: tuple[int, ...], dtype: np.dtype) -> np.ndarray:
    """A read-only array over ``shape`` items of ``dtype`` at ``offset`` of a file (fd or path)."""
    nbytes = math.prod(shape) * dtype.itemsize
    if nbytes == 0:
        return np.empty(shape, dtype)
    if isinstance(source, int):
        mapped = mmap.mmap(source, 0, access=mmap.ACCESS_READ)
    else:
        with open(source, "rb") as f:
            mapped = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    if offset + nbytes > len(mapped):
        detail = f"ends early: {nbytes} bytes at offset {offset} go past its end; it is truncated"
        raise DataError("file", detail)
    return np.frombuffer(mapped, dtype=dtype, count=math.prod(shape), offset=offset).reshape(shape)


def _mapping(array: np.ndarray) -> mmap.mmap | None:
    """The mmap an array views, if any."""
    base: object = array
    while base is not None and not isinstance(base, mmap.mmap):
        base = base.obj if isinstance(base, memoryview) else getattr(base, "base", None)
    return base


def row_blocks(array: np.ndarray) -> Iterator[np.ndarray]:
    """Contiguous row blocks of about BLOCK_BYTES; pages of a mapped array are dropped from
    this process once their block has been used, so copying it out keeps memory flat."""
    row_bytes = max(1, array[:1].nbytes)
    step = max(1, BLOCK_BYTES // row_bytes)
    mapping = _mapping(array)
    for start in range(0, len(array), step):
        yield np.ascontiguousarray(array[start : start + step])
        if mapping is not None:
            mapping.madvise(mmap.MADV_DONTNEED)


# --- single frames as images -----------------------------------------------------------------


def decode_image(data: bytes, where: str) -> np.ndarray:
    """A PNG or JPEG as (H, W, C) uint8: greyscale stays C=1, anything else becomes RGB."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data), formats=("PNG", "JPEG")) as image:
            width, height = image.size
            check_frame_size(where, height, width)
            converted = image.convert("L" if image.mode in ("L", "1", "I;16", "I") else "RGB")
            array = np.asarray(converted, dtype=np.uint8)
    except UnidentifiedImageError:
        raise DataError(where, "is not a PNG or JPEG image") from None
    except (OSError, ValueError, SyntaxError) as err:
        raise DataError(where, f"is not a readable PNG or JPEG image ({err}); is it truncated?") from None
    return array[:, :, None] if array.ndim == 2 else array


def encode_png(frame: np.ndarray) -> bytes:
    """One (H, W, C) uint8 frame as PNG bytes."""
    from PIL import Image

    image = Image.fromarray(frame[:, :, 0] if frame.shape[2] == 1 else frame)
    out = io.BytesIO()
    image.save(out, format="PNG", compress_level=1)
    return out.getvalue()
