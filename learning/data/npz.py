""".npz archives (``numpy.savez``), read without unpickling anything, and the canonical writer.

Members are decoded from their ``.npy`` header and raw bytes (an object dtype is refused
from the header alone), in chunks straight into their target dtype. Camera frames
(``images_<cam>``, uint8) are mapped read-only where the member is stored uncompressed (the
canonical file always is), else copied in chunks into a staging file (``learning.data.frames``).
"""

from __future__ import annotations

import logging
import lzma
import os
import struct
import zipfile
import zlib
from pathlib import Path
from typing import IO

import numpy as np

from learning.data.demonstrations import CAMERA_NAME, Demonstrations
from learning.data.formats import (
    CHUNK_BYTES,
    DataError,
    build_demonstrations,
    check_numeric,
    check_size,
    is_discrete,
)
from learning.data.frames import FrameFile, map_array, row_blocks

log = logging.getLogger(__name__)

NPZ_ARRAYS = (
    "observations", "actions", "next_observations", "rewards", "terminals", "truncations",
    "timeouts", "episode_ids", "episode_starts", "action_low", "action_high", "num_actions",
)  # fmt: skip
"""Arrays an .npz may hold (``timeouts`` is D4RL's name for truncations), with ``images_<cam>``
camera frames; others are ignored."""
IMAGES_PREFIX = "images_"

_ZIP_ERRORS = (
    zipfile.BadZipFile, zlib.error, lzma.LZMAError, EOFError, OSError, NotImplementedError,
    RuntimeError, UnicodeDecodeError,
)  # fmt: skip
"""What zipfile and its decompressors raise on damaged, encrypted or exotic archives."""


def read_npz(path: str | Path) -> Demonstrations:
    """Arrays of an .npz archive (see NPZ_ARRAYS), decoded member by member."""
    try:
        npz = np.load(path, allow_pickle=False)  # only the archive: members are read below
    except (*_ZIP_ERRORS, ValueError) as err:
        raise DataError("file", f"is not a readable .npz archive ({err}); is it truncated?") from err
    with npz:
        members = {info.filename.removesuffix(".npy"): info for info in npz.zip.infolist()}
        arrays = {key: _read_member(npz.zip, info, key) for key, info in members.items() if key in NPZ_ARRAYS}
        cameras = sorted(key for key in members if key.startswith(IMAGES_PREFIX))
        images = {
            key.removeprefix(IMAGES_PREFIX): _read_frames(path, npz.zip, members[key], key) for key in cameras
        }
    if "observations" not in arrays:
        found = ", ".join(sorted(members)) or "nothing"
        raise DataError("observations", f"missing: the archive holds {found}")
    if ignored := sorted(set(members) - set(NPZ_ARRAYS) - set(cameras)):
        log.info("ignoring npz members %s", ignored)
    if "truncations" not in arrays and "timeouts" in arrays:
        arrays["truncations"] = arrays["timeouts"]
    arrays.pop("timeouts", None)
    return build_demonstrations(**arrays, images=images)


def _read_frames(path: str | Path, archive: zipfile.ZipFile, info: zipfile.ZipInfo, key: str) -> np.ndarray:
    """A camera's (T, H, W, C) uint8 frames: mapped if stored uncompressed, else staged in chunks."""
    if not CAMERA_NAME.fullmatch(key[len(IMAGES_PREFIX) :]):
        raise DataError(key, "names an invalid camera: 1-64 letters, digits, '_' or '-'")
    try:
        with archive.open(info) as fp:
            shape, fortran_order, dtype = _npy_header(fp, key)
            if dtype != np.uint8 or len(shape) != 4:
                raise DataError(key, f"is {dtype} of shape {shape}; frames must be uint8 (T, H, W, C)")
            if _is_mappable(info) and not fortran_order:
                return map_array(path, _data_offset(path, info) + fp.tell(), shape, dtype)
            return _stage_frames(Path(path).parent, fp, key, shape, fortran_order)
    except _ZIP_ERRORS as err:
        raise DataError(key, f"cannot be read ({err}); the file is truncated or corrupt") from err


def _is_mappable(info: zipfile.ZipInfo) -> bool:
    return info.compress_type == zipfile.ZIP_STORED and not info.flag_bits & 0x1


def _data_offset(path: str | Path, info: zipfile.ZipInfo) -> int:
    """Where a stored member's bytes start: after its local header (whose extra field may
    differ from the central directory's)."""
    with open(path, "rb") as f:
        header = os.pread(f.fileno(), 30, info.header_offset)
    if len(header) != 30 or header[:4] != b"PK\x03\x04":
        raise DataError(info.filename, "has a damaged local header; the file is corrupt")
    name_length, extra_length = struct.unpack("<2H", header[26:30])
    return info.header_offset + 30 + name_length + extra_length


def _stage_frames(
    directory: Path, fp: IO[bytes], key: str, shape: tuple[int, ...], fortran_order: bool
) -> np.ndarray:
    rows, height, width, channels = shape if not fortran_order else shape[::-1]
    if fortran_order:  # a transposed array: rare, small in practice; read whole
        out = np.empty(shape[::-1], np.uint8)
        _read_into(fp, out.reshape(-1), np.dtype(np.uint8), key)
        return np.ascontiguousarray(out.T)
    frame_bytes = height * width * channels
    step = max(1, CHUNK_BYTES // max(1, frame_bytes))
    with FrameFile(directory, key, (rows, height, width, channels)) as staged:
        for start in range(0, rows, step):
            count = min(step, rows - start)
            data = fp.read(count * frame_bytes)
            if len(data) != count * frame_bytes:
                raise DataError(key, "ends early; the file is truncated or corrupt")
            staged.append(np.frombuffer(data, np.uint8).reshape(count, height, width, channels))
        if fp.read(1):
            raise DataError(key, "has bytes after its data; the file is corrupt")
        return staged.finish()


def read_frame(path: str | Path, camera: str, index: int) -> np.ndarray:
    """One (H, W, C) frame of a stored .npz's ``images_<camera>`` without reading the rest.

    KeyError for an unknown camera, IndexError for a row out of range."""
    key = IMAGES_PREFIX + camera
    with zipfile.ZipFile(path) as archive:
        try:
            info = archive.getinfo(key + ".npy")
        except KeyError:
            raise KeyError(camera) from None
        with archive.open(info) as fp:
            shape, _, _ = _npy_header(fp, key)
            if not 0 <= index < shape[0]:
                raise IndexError(index)
            frame_bytes = shape[1] * shape[2] * shape[3]
            if _is_mappable(info):
                with open(path, "rb") as f:
                    start = _data_offset(path, info) + fp.tell() + index * frame_bytes
                    data = os.pread(f.fileno(), frame_bytes, start)
            else:
                fp.seek(fp.tell() + index * frame_bytes)
                data = fp.read(frame_bytes)
    return np.frombuffer(data, np.uint8).reshape(shape[1:])


def write_npz(path: str | Path, arrays: dict[str, np.ndarray]) -> None:
    """An uncompressed .npz of ``arrays`` that ``np.load`` reads, written member by member and
    block by block (a mapped camera array is copied without being read whole), with fixed
    timestamps so that the same arrays always give the same bytes."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED, allowZip64=True) as archive:
        for name, array in arrays.items():
            info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            with archive.open(info, "w", force_zip64=True) as out:
                _write_npy(out, np.asarray(array))


def _write_npy(out: IO[bytes], array: np.ndarray) -> None:
    descr = np.lib.format.dtype_to_descr(array.dtype)
    header = {"descr": descr, "fortran_order": False, "shape": array.shape}
    try:
        np.lib.format.write_array_header_1_0(out, header)
    except ValueError:  # a header over 64 KiB (never for these arrays)
        np.lib.format.write_array_header_2_0(out, header)
    if array.ndim == 0 or array.size == 0:
        out.write(array.tobytes())
        return
    for block in row_blocks(array):
        out.write(memoryview(block.reshape(-1).view(np.uint8)))  # type: ignore[arg-type]


def _read_member(archive: zipfile.ZipFile, info: zipfile.ZipInfo, key: str) -> np.ndarray:
    """Decode one ``.npy`` member in chunks, straight into its target dtype."""
    try:
        with archive.open(info) as fp:
            shape, fortran_order, dtype = _npy_header(fp, key)
            target = _npz_target_dtype(key, dtype, shape)
            check_size(key, shape, max(target.itemsize, dtype.itemsize))
            out = np.empty(shape[::-1] if fortran_order else shape, dtype=target)
            _read_into(fp, out.reshape(-1), dtype, key)
            if fp.read(1):
                raise DataError(key, "has bytes after its data; the file is corrupt")
    except _ZIP_ERRORS as err:
        raise DataError(key, f"cannot be read ({err}); the file is truncated or corrupt") from err
    return np.ascontiguousarray(out.T) if fortran_order else out


_NPY_HEADER_READERS = {
    (1, 0): np.lib.format.read_array_header_1_0,
    (2, 0): np.lib.format.read_array_header_2_0,
}


def _npy_header(fp: IO[bytes], key: str) -> tuple[tuple[int, ...], bool, np.dtype]:
    """Shape, order and dtype from a member's header, before any of its data is read."""
    try:
        version = np.lib.format.read_magic(fp)
        read_header = _NPY_HEADER_READERS.get(version)
        header = read_header(fp) if read_header else None
    except ValueError as err:
        raise DataError(key, f"is not a valid .npy array ({err})") from err
    if header is None:
        raise DataError(key, f"uses .npy format version {version}; save it with numpy.savez")
    shape, fortran_order, dtype = header
    if dtype.hasobject:
        raise DataError(key, "holds Python objects (a pickled array), which are never loaded; save numbers")
    check_numeric(key, dtype)
    if any(n < 0 for n in shape):
        raise DataError(key, f"declares an invalid shape {shape}")
    return shape, fortran_order, dtype


def _npz_target_dtype(key: str, dtype: np.dtype, shape: tuple[int, ...]) -> np.dtype:
    if key in ("observations", "next_observations", "rewards"):
        return np.dtype(np.float32)
    if key == "actions":
        return np.dtype(np.int64 if is_discrete(dtype, shape) else np.float32)
    return dtype.newbyteorder("=")  # small arrays: converted by build_demonstrations


def _read_into(fp: IO[bytes], flat: np.ndarray, dtype: np.dtype, key: str) -> None:
    step = max(1, CHUNK_BYTES // dtype.itemsize)
    with np.errstate(over="ignore", invalid="ignore"):
        for start in range(0, flat.size, step):
            count = min(step, flat.size - start)
            data = fp.read(count * dtype.itemsize)
            if len(data) != count * dtype.itemsize:
                raise DataError(key, "ends early; the file is truncated or corrupt")
            flat[start : start + count] = np.frombuffer(data, dtype=dtype)
