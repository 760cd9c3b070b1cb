"""Camera frames for ``/v1/predict``: uint8 arrays as base64 PNG strings, with the standard library only.

PNG over nested lists: for one 64 x 64 RGB frame, encoding it (zlib level 1, no row filter) and
base64 take ~0.1 ms here and the server decodes it in ~0.1 ms, where ``tolist()`` + JSON take
~2 ms and the server's parse of the 12,288 numbers ~1.2 ms (benchmarks/predict_latency.py).
"""

from __future__ import annotations

import base64
import struct
import zlib
from typing import Any

import numpy as np

SIGNATURE = b"\x89PNG\r\n\x1a\n"
COLOUR_TYPES = {1: 0, 3: 2}
"""Channels -> PNG colour type (greyscale, RGB)."""


def png(frame: np.ndarray, level: int = 1) -> bytes:
    """An (H, W, C) uint8 frame (C = 1 or 3; (H, W) is greyscale) as PNG bytes."""
    if frame.ndim == 2:
        frame = frame[..., None]
    if frame.ndim != 3 or frame.shape[2] not in COLOUR_TYPES or frame.dtype != np.uint8:
        raise ValueError(f"a frame must be (H, W, 1 or 3) uint8, got {frame.shape} {frame.dtype}")
    height, width, channels = frame.shape
    rows = np.zeros((height, 1 + width * channels), dtype=np.uint8)  # filter byte 0 (none) per row
    rows[:, 1:] = frame.reshape(height, -1)
    header = struct.pack(">IIBBBBB", width, height, 8, COLOUR_TYPES[channels], 0, 0, 0)
    data = zlib.compress(rows.tobytes(), level)
    return b"".join([SIGNATURE, _chunk(b"IHDR", header), _chunk(b"IDAT", data), _chunk(b"IEND", b"")])


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def encode_frames(frames: Any, where: str, *, history: bool = False) -> list[Any]:
    """(B, H, W, C) uint8 frames as one base64 PNG per row; with ``history``, (B, T, H, W, C) as
    per row a list of T strings."""
    array = np.asarray(frames)
    if array.dtype != np.uint8:
        raise ValueError(f"{where}: frames must be uint8 (0..255), got {array.dtype}")
    if array.ndim != (5 if history else 4):
        raise ValueError(f"{where}: expected {'(B, T, H, W, C)' if history else '(B, H, W, C)'}, "
                         f"got {array.shape}")
    if history:
        return [[_base64(step) for step in row] for row in array]
    return [_base64(frame) for frame in array]


def _base64(frame: np.ndarray) -> str:
    return base64.b64encode(png(frame)).decode("ascii")
