""".npz archives (``numpy.savez``), read without unpickling anything.

Members are decoded from their ``.npy`` header and raw bytes (an object dtype is refused
from the header alone), in chunks straight into their target dtype.
"""

from __future__ import annotations

import logging
import lzma
import zipfile
import zlib
from pathlib import Path
from typing import IO

import numpy as np

from learning.data.demonstrations import Demonstrations
from learning.data.formats import (
    CHUNK_BYTES,
    DataError,
    build_demonstrations,
    check_numeric,
    check_size,
    is_discrete,
)

log = logging.getLogger(__name__)

NPZ_ARRAYS = (
    "observations", "actions", "next_observations", "rewards", "terminals", "truncations",
    "timeouts", "episode_ids", "episode_starts", "action_low", "action_high", "num_actions",
)  # fmt: skip
"""Arrays an .npz may hold (``timeouts`` is D4RL's name for truncations); others are ignored."""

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
    if "observations" not in arrays:
        found = ", ".join(sorted(members)) or "nothing"
        raise DataError("observations", f"missing: the archive holds {found}")
    if ignored := sorted(set(members) - set(NPZ_ARRAYS)):
        log.info("ignoring npz members %s", ignored)
    if "truncations" not in arrays and "timeouts" in arrays:
        arrays["truncations"] = arrays["timeouts"]
    arrays.pop("timeouts", None)
    return build_demonstrations(**arrays)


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
