"""Camera frames of a predict request -> ``{camera: (B, H, W, C) uint8}``, checked against the policy.

A frame is a base64 PNG or JPEG string (optionally a ``data:image/...;base64,`` URL) or an
H x W x C nested list of integers 0..255 (H x W when C = 1). Every problem is an
``InvalidInput`` naming the field, the camera and the row, e.g.
``images.top: row 3 is (32, 32, 3), expected (64, 64, 3)``. A string frame is opened as PNG
or JPEG only, and its header's size is checked before any pixel is decoded, so a small body
cannot expand into a huge image.
"""

from __future__ import annotations

import binascii
import io
import struct
import zlib
from typing import Any

import numpy as np
from PIL import Image

from app.errors import InvalidInput, PayloadTooLarge

Shape = tuple[int, int, int]
SIGNATURES = (b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff")
FORMATS = ("PNG", "JPEG")
METADATA_ALLOWANCE = 1 << 20
"""Bytes an encoded frame may hold beyond twice its raw pixels (ICC profiles, EXIF)."""
MAX_DECODED_BYTES = 256 << 20
"""Pixels one request may decode, over all the frames of a field: a PNG of one colour is a few hundred
bytes whatever its size, so a small body could otherwise ask for gigabytes."""


def decode_images(
    images: dict[str, list[Any]] | None,
    expected: dict[str, Shape],
    rows: int | None,
    *,
    history: bool = False,
) -> dict[str, np.ndarray]:
    """``images`` (one frame per row) or, with ``history``, ``image_history`` (per row a list of
    frames, oldest first) as uint8 arrays (B, H, W, C) / (B, history, H, W, C).

    ``rows`` is the number of observations sent (None: the cameras say it, and must agree).
    ``image_history`` is not required to name every camera here: ``Policy.predict`` says what
    a policy needs. Each field may decode up to ``MAX_DECODED_BYTES`` (413 beyond).
    """
    field = "image_history" if history else "images"
    images = images or {}
    names = ", ".join(sorted(expected)) or "none: this policy takes no cameras"
    for camera in images:
        if camera not in expected:
            raise InvalidInput(f"{field}: unknown camera {camera!r} (expected: {names})")
    if not history:
        for camera in sorted(expected):
            if camera not in images:
                raise InvalidInput(f"{field}: missing camera {camera!r} (expected: {names})")
    _check_decoded_size(images, expected, field, history)
    out: dict[str, np.ndarray] = {}
    counted = None if rows is None else ("observations", rows)
    for camera in sorted(images):
        frames = images[camera]
        where = f"{field}.{camera}"
        if not isinstance(frames, list):
            raise InvalidInput(f"{where}: must be a list with one entry per row")
        if counted is None:
            counted = (where, len(frames))
        elif len(frames) != counted[1]:
            raise InvalidInput(f"{where}: {len(frames)} rows, but {counted[0]} has {counted[1]}")
        height, width, channels = expected[camera]
        shape = (height, width, channels)
        out[camera] = _history(frames, shape, where) if history else _frames(frames, shape, where)
    return out


def _check_decoded_size(images: dict[str, list[Any]], expected: dict[str, Shape], field: str,
                        history: bool) -> None:
    total = 0
    for camera, frames in images.items():
        if isinstance(frames, list):
            count = sum(len(f) for f in frames if isinstance(f, list)) if history else len(frames)
            total += count * int(np.prod(expected[camera]))
    if total > MAX_DECODED_BYTES:
        raise PayloadTooLarge(f"{field}: the frames decode to {total >> 20} MiB, more than the "
                              f"{MAX_DECODED_BYTES >> 20} MiB one request may; send fewer rows a request")


def image_rows(images: dict[str, list[Any]] | None) -> int | None:
    """How many rows a request's ``images`` hold (its first camera's), None without cameras."""
    for frames in (images or {}).values():
        return len(frames) if isinstance(frames, list) else None
    return None


def _frames(frames: list[Any], shape: Shape, where: str) -> np.ndarray:
    out = np.empty((len(frames), *shape), dtype=np.uint8)
    for row, frame in enumerate(frames):
        out[row] = decode_frame(frame, shape, f"{where}: row {row}")
    return out


def _history(rows: list[Any], shape: Shape, where: str) -> np.ndarray:
    steps = None
    for row, frames in enumerate(rows):
        if not isinstance(frames, list):
            raise InvalidInput(f"{where}: row {row} must be a list of past frames, oldest first")
        if steps is None:
            steps = len(frames)
        elif len(frames) != steps:
            raise InvalidInput(f"{where}: row {row} has {len(frames)} past frames, row 0 has {steps}")
    out = np.empty((len(rows), steps or 0, *shape), dtype=np.uint8)
    for row, frames in enumerate(rows):
        for step, frame in enumerate(frames):
            out[row, step] = decode_frame(frame, shape, f"{where}: row {row} frame {step}")
    return out


def decode_frame(frame: Any, shape: Shape, where: str) -> np.ndarray:
    """One frame as (H, W, C) uint8 of exactly ``shape``; ``where`` starts every error message."""
    if isinstance(frame, str):
        return _from_string(frame, shape, where)
    if isinstance(frame, list):
        return _from_list(frame, shape, where)
    raise InvalidInput(f"{where} must be a base64 PNG/JPEG string or an H x W x C list of integers 0..255")


def _from_list(frame: list[Any], shape: Shape, where: str) -> np.ndarray:
    try:
        array = np.asarray(frame)
    except (ValueError, TypeError):
        raise InvalidInput(f"{where} is not a regular H x W x C list") from None
    if array.ndim == 2 and shape[2] == 1:
        array = array[..., None]
    if array.shape != shape:
        raise InvalidInput(f"{where} is {_shape(array.shape)}, expected {_shape(shape)}")
    if array.dtype.kind not in "iu":
        raise InvalidInput(f"{where} must hold integers 0..255 (got {array.dtype.name} values)")
    if array.size and (array.min() < 0 or array.max() > 255):
        raise InvalidInput(f"{where} has values outside 0..255")
    return array


def _from_string(text: str, shape: Shape, where: str) -> np.ndarray:
    height, width, channels = shape
    if text.startswith("data:"):
        head, comma, text = text.partition(",")
        if not comma or not head.endswith(";base64"):
            raise InvalidInput(f"{where} is a data URL that is not data:image/png;base64,... or image/jpeg")
    if len(text) > (2 * height * width * channels + METADATA_ALLOWANCE) * 4 // 3 + 4:
        raise InvalidInput(f"{where} is {len(text)} characters of base64, far more than a "
                           f"{height} x {width} image needs")
    try:
        data = binascii.a2b_base64(text, strict_mode=True)
    except (binascii.Error, ValueError):
        raise InvalidInput(f"{where} is not valid base64") from None
    if not data.startswith(SIGNATURES):
        raise InvalidInput(f"{where} is not a PNG or JPEG image")
    try:
        image = Image.open(io.BytesIO(data), formats=FORMATS)
        if image.size != (width, height):  # from the header: nothing is decoded yet
            bands = len(image.getbands())
            raise InvalidInput(f"{where} is {_shape((image.size[1], image.size[0], bands))}, "
                               f"expected {_shape(shape)}")
        pixels = np.asarray(image.convert("RGB" if channels == 3 else "L"))
    except InvalidInput:
        raise
    except Image.DecompressionBombError:
        raise InvalidInput(f"{where} declares an image far larger than {_shape(shape)}") from None
    except (OSError, ValueError, SyntaxError, EOFError, struct.error, zlib.error):
        raise InvalidInput(f"{where} is not a decodable PNG or JPEG image") from None
    return pixels if channels == 3 else pixels[..., None]


def _shape(shape: tuple[int, ...]) -> str:
    return f"({', '.join(map(str, shape))})"
