"""Readers for every accepted demonstration format, and the checks they all share.

Each reader turns a file into :class:`Demonstrations` or raises :class:`DataError`.
Nothing here unpickles: npz members are decoded from their ``.npy`` header and raw bytes
(an object dtype is refused from the header alone), and HDF5 is read only through hard
links to data stored inside the file (no external links, external storage or virtual
datasets, which could pull in other files on the server).

Large arrays are decoded in chunks straight into their final dtype (float32 / int64), so
parsing needs about one copy of the returned arrays, not of the source dtype on top.
"""

from __future__ import annotations

import codecs
import json
import logging
import lzma
import math
import re
import zipfile
import zlib
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import h5py
import numpy as np

from learning.demos import ActionSpec, Demonstrations

log = logging.getLogger(__name__)

MAX_OBSERVATION_DIM = 65_536
"""Widest accepted (flattened) observation: two 84x84x3 camera images fit."""
MAX_ACTION_DIM = 1_024
"""Widest accepted continuous action vector."""
MAX_NUM_ACTIONS = 10_000
"""Largest accepted discrete action id + 1 (it sizes the policy's output layer)."""
MAX_ARRAY_BYTES = 4 << 30
"""Largest single decoded array; refuses decompression bombs before allocating."""
_CHUNK_BYTES = 1 << 22

NPZ_ARRAYS = (
    "observations", "actions", "next_observations", "rewards", "terminals", "truncations",
    "timeouts", "episode_ids", "episode_starts", "action_low", "action_high", "num_actions",
)  # fmt: skip
"""Arrays an .npz may hold (``timeouts`` is D4RL's name for truncations); others are ignored."""
JSON_EPISODE_FIELDS = ("observations", "actions", "rewards", "terminals", "truncations")
"""Keys a JSON episode may hold; any other key is refused (it is usually a typo)."""
_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


class DataError(ValueError):
    """A dataset was rejected: ``field`` names the array, key or line at fault, ``detail`` why."""

    def __init__(self, field: str, detail: str) -> None:
        super().__init__(f"{field}: {detail}")
        self.field = field
        self.detail = detail


# --- checks shared by every format -------------------------------------------------------


def check_numeric(field: str, dtype: np.dtype) -> None:
    """Accept bool, integer and real floating dtypes only."""
    if dtype.kind in "biuf":
        return
    what = {
        "U": "strings", "S": "byte strings", "c": "complex numbers", "V": "structured records",
        "M": "datetimes", "m": "timedeltas", "O": "objects, strings, nulls or mixed types",
    }.get(dtype.kind, "values")  # fmt: skip
    raise DataError(field, f"holds {what} (dtype {dtype}); expected real numbers")


def check_finite(field: str, array: np.ndarray, row_offset: int = 0) -> None:
    """Refuse NaN/Inf, naming the first bad row; scans in chunks to bound memory."""
    if array.dtype.kind != "f" or array.size == 0:
        return
    step = _rows_per_chunk(array)
    for start in range(0, len(array), step):
        chunk = array[start : start + step]
        with np.errstate(over="ignore", invalid="ignore"):
            if np.isfinite(chunk.sum()):  # fast path: a NaN/Inf anywhere makes the sum one
                continue
        finite = np.isfinite(chunk).reshape(len(chunk), -1).all(axis=1)
        if not finite.all():
            row = row_offset + start + int(np.argmin(finite))
            raise DataError(
                field,
                f"row {row} holds NaN or Inf (or a value beyond float32 range); fix or drop it",
            )


def _rows_per_chunk(array: np.ndarray) -> int:
    row_bytes = array.itemsize * math.prod(array.shape[1:])
    return max(1, _CHUNK_BYTES // max(1, row_bytes))


def _as_float32(field: str, array: np.ndarray) -> np.ndarray:
    check_numeric(field, array.dtype)
    with np.errstate(over="ignore", invalid="ignore"):
        out = array.astype(np.float32, copy=False)
    check_finite(field, out)
    return out


def _as_integers(field: str, array: np.ndarray) -> np.ndarray:
    """int64 copy of integer data; floats only when every value is a whole number."""
    check_numeric(field, array.dtype)
    if array.dtype.kind == "f" and not np.all(np.isfinite(array) & (array == np.round(array))):
        raise DataError(field, "must hold whole numbers")
    return array.astype(np.int64, copy=False)


def _as_flags(field: str, array: np.ndarray, length: int) -> np.ndarray:
    """(T,) bool from booleans or 0/1 numbers."""
    array = _per_step(field, array, length)
    check_numeric(field, array.dtype)
    bad = np.flatnonzero((array != 0) & (array != 1))
    if bad.size:
        row = int(bad[0])
        raise DataError(field, f"row {row} is {array[row]}; expected booleans or 0/1")
    return array.astype(bool, copy=False)


def _per_step(field: str, array: np.ndarray, length: int) -> np.ndarray:
    """Check an array holds one scalar per transition: (T,) or (T, 1) -> (T,)."""
    _check_rows(field, array, length)
    if array.ndim == 2 and array.shape[1] == 1:
        array = array[:, 0]
    if array.ndim != 1:
        raise DataError(field, f"must have shape (T,), one value per transition; got {array.shape}")
    return array


def _check_rows(field: str, array: np.ndarray, length: int) -> None:
    rows = array.shape[0] if array.ndim else 0
    if rows != length:
        raise DataError(field, f"has {rows} rows but observations has {length}; give one row per transition")


def is_discrete(dtype: np.dtype, shape: tuple[int, ...]) -> bool:
    """Integer or bool actions of shape (T,) or (T, 1) are discrete ids."""
    return dtype.kind in "biu" and (len(shape) == 1 or (len(shape) == 2 and shape[1] == 1))


# --- assembling Demonstrations from arrays --------------------------------------------------


def build_demonstrations(
    observations: np.ndarray,
    actions: np.ndarray | None = None,
    *,
    episode_ids: np.ndarray | None = None,
    episode_starts: np.ndarray | None = None,
    rewards: np.ndarray | None = None,
    terminals: np.ndarray | None = None,
    truncations: np.ndarray | None = None,
    next_observations: np.ndarray | None = None,
    action_low: np.ndarray | None = None,
    action_high: np.ndarray | None = None,
    num_actions: np.ndarray | None = None,
) -> Demonstrations:
    """Validate flat per-transition arrays of any numeric dtype and convert them.

    Episodes come from ``episode_ids``, else ``episode_starts``, else the rows where
    ``terminals | truncations`` is set, else the whole dataset is one episode.
    """
    obs = _observations("observations", observations)
    length = len(obs)
    flags = {
        name: None if value is None else _as_flags(name, value, length)
        for name, value in (("terminals", terminals), ("truncations", truncations))
    }
    acts = None if actions is None else _actions(actions, length)
    return Demonstrations(
        observations=obs,
        actions=acts,
        episode_ids=_episode_ids(episode_ids, episode_starts, flags, length),
        rewards=_rewards(rewards, length),
        terminals=flags["terminals"],
        truncations=flags["truncations"],
        next_observations=_next_observations(next_observations, obs.shape),
        action_spec=_action_spec(acts, action_low, action_high, num_actions),
    )


def _observations(field: str, array: np.ndarray) -> np.ndarray:
    if array.ndim != 2:
        raise DataError(
            field,
            f"must be 2-D (T, obs_dim), one row per transition; got shape {array.shape}"
            " (store scalar observations as (T, 1); flatten images with reshape(T, -1))",
        )
    if array.shape[0] == 0:
        raise DataError(field, "is empty: the dataset has no transitions")
    if not 0 < array.shape[1] <= MAX_OBSERVATION_DIM:
        raise DataError(field, f"has {array.shape[1]} features; 1 to {MAX_OBSERVATION_DIM} allowed")
    return _as_float32(field, array)


def _rewards(array: np.ndarray | None, length: int) -> np.ndarray | None:
    return None if array is None else _as_float32("rewards", _per_step("rewards", array, length))


def _next_observations(array: np.ndarray | None, shape: tuple[int, ...]) -> np.ndarray | None:
    if array is None:
        return None
    if array.shape != shape:
        raise DataError("next_observations", f"has shape {array.shape} but observations has {shape}")
    return _as_float32("next_observations", array)


def _actions(array: np.ndarray, length: int) -> np.ndarray:
    """(T,) int64 discrete ids or (T, act_dim) float32 continuous actions."""
    _check_rows("actions", array, length)
    check_numeric("actions", array.dtype)
    if is_discrete(array.dtype, array.shape):
        ids = array.reshape(length).astype(np.int64, copy=False)
        _check_action_ids(ids)
        return ids
    continuous = _as_float32("actions", array.reshape(length, -1))
    if not 0 < continuous.shape[1] <= MAX_ACTION_DIM:
        raise DataError("actions", f"has {continuous.shape[1]} dims; 1 to {MAX_ACTION_DIM} allowed")
    return continuous


def _check_action_ids(ids: np.ndarray) -> None:
    negative = np.flatnonzero(ids < 0)
    if negative.size:
        row = int(negative[0])
        raise DataError("actions", f"row {row} holds discrete action {ids[row]}; ids start at 0")
    if ids.max() >= MAX_NUM_ACTIONS:
        raise DataError("actions", f"holds discrete action id {ids.max()}; at most {MAX_NUM_ACTIONS - 1}")


def _episode_ids(
    ids: np.ndarray | None,
    starts: np.ndarray | None,
    flags: dict[str, np.ndarray | None],
    length: int,
) -> np.ndarray:
    if ids is not None:
        return _renumber(_as_integers("episode_ids", _per_step("episode_ids", ids, length)))
    if starts is not None:
        begins = _as_flags("episode_starts", starts, length).copy()
    else:
        done = np.zeros(length, bool)
        for flag in flags.values():
            if flag is not None:
                done |= flag
        begins = np.concatenate([[True], done[:-1]])
    begins[0] = True
    return np.cumsum(begins, dtype=np.int64) - 1


def _renumber(ids: np.ndarray) -> np.ndarray:
    """Map episode labels to 0..E-1 in order of appearance; each label's rows contiguous."""
    begins = np.concatenate([[True], ids[1:] != ids[:-1]])
    labels, counts = np.unique(ids[begins], return_counts=True)
    if (counts > 1).any():
        label = labels[np.argmax(counts > 1)]
        rows = np.flatnonzero(begins & (ids == label))
        raise DataError(
            "episode_ids",
            f"episode {label} appears in separate blocks (rows {rows[0]} and {rows[1]});"
            " store each episode's rows together",
        )
    return np.cumsum(begins, dtype=np.int64) - 1


def _action_spec(
    actions: np.ndarray | None,
    low: np.ndarray | None,
    high: np.ndarray | None,
    num_actions: np.ndarray | None,
) -> ActionSpec:
    if actions is None:
        return ActionSpec("none")
    if actions.ndim == 1:
        return ActionSpec("discrete", 1, _num_actions(actions, num_actions))
    dim = actions.shape[1]
    low_list = _bound("action_low", low, dim, actions.min(axis=0))
    high_list = _bound("action_high", high, dim, actions.max(axis=0))
    if any(lo > hi for lo, hi in zip(low_list, high_list, strict=True)):
        raise DataError("action_low", "must not exceed action_high")
    return ActionSpec("continuous", dim, None, low_list, high_list)


def _num_actions(ids: np.ndarray, given: np.ndarray | None) -> int:
    seen = int(ids.max()) + 1
    if given is None:
        return seen
    n = int(_as_integers("num_actions", given.reshape(-1))[0]) if given.size == 1 else -1
    if not seen <= n <= MAX_NUM_ACTIONS:
        raise DataError("num_actions", f"must be one number from {seen} to {MAX_NUM_ACTIONS}")
    return n


def _bound(field: str, given: np.ndarray | None, dim: int, data: np.ndarray) -> list[float]:
    if given is None:
        return [float(v) for v in data]
    if given.shape != (dim,):
        raise DataError(field, f"must have shape ({dim},), one bound per action dim")
    check_numeric(field, given.dtype)
    if not np.isfinite(given).all():
        raise DataError(field, "must be finite")
    return [float(v) for v in given]


# --- format detection ---------------------------------------------------------------------

_FORMAT_HINTS = (
    (b"\x93NUMPY", "a single .npy array; bundle the arrays into an .npz with numpy.savez"),
    (b"\x80", "a Python pickle, which is never loaded; save arrays with numpy.savez"),
    (b"\x1f\x8b", "gzip-compressed; upload the file uncompressed"),
    (b"[", "a JSON array; use JSON Lines (one episode object per line) or POST JSON episodes"),
)


def detect_format(path: str | Path) -> str:
    """Name the format from the file's content: npz, minari, robomimic or jsonl."""
    with _open_binary(path) as f:
        head = f.read(8)
        if head.startswith((b"PK\x03\x04", b"PK\x05\x06")):
            return "npz"
        if _has_hdf5_signature(f):
            return _hdf5_layout(path)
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


def _open_binary(path: str | Path) -> IO[bytes]:
    try:
        return open(path, "rb")
    except OSError as err:
        raise DataError("file", f"cannot be read ({err.strerror})") from err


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


# --- npz ------------------------------------------------------------------------------------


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
            _check_size(key, shape, max(target.itemsize, dtype.itemsize))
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


def _check_size(field: str, shape: tuple[int, ...], itemsize: int) -> None:
    if math.prod(shape) * itemsize > MAX_ARRAY_BYTES:
        raise DataError(field, f"declares shape {shape}, over the {MAX_ARRAY_BYTES >> 30} GiB limit")


def _read_into(fp: IO[bytes], flat: np.ndarray, dtype: np.dtype, key: str) -> None:
    step = max(1, _CHUNK_BYTES // dtype.itemsize)
    with np.errstate(over="ignore", invalid="ignore"):
        for start in range(0, flat.size, step):
            count = min(step, flat.size - start)
            data = fp.read(count * dtype.itemsize)
            if len(data) != count * dtype.itemsize:
                raise DataError(key, "ends early; the file is truncated or corrupt")
            flat[start : start + count] = np.frombuffer(data, dtype=dtype)


# --- JSON episodes (JSON Lines files and JSON request bodies) ---------------------------------


def read_jsonl(path: str | Path) -> Demonstrations:
    """One episode object per line; blank lines are skipped."""
    return episodes_to_demonstrations(_jsonl_episodes(path))


def _jsonl_episodes(path: str | Path) -> Iterator[tuple[str, Any]]:
    with _open_binary(path) as f:
        for number, line in enumerate(f, start=1):
            if number == 1:
                line = line.removeprefix(codecs.BOM_UTF8)
            if not line.strip():
                continue
            try:
                yield f"line {number}", json.loads(line)
            except json.JSONDecodeError as err:
                raise DataError(
                    f"line {number}", f"is not valid JSON ({err.msg}, column {err.colno})"
                ) from err
            except (UnicodeDecodeError, RecursionError) as err:
                raise DataError(f"line {number}", f"is not valid UTF-8 JSON ({err})") from err


def episodes_to_demonstrations(episodes: Iterable[tuple[str, Any]]) -> Demonstrations:
    """Concatenate (label, episode object) pairs; the label names the episode in errors.

    Discrete actions need every value to be a JSON integer or boolean; one float makes
    the actions continuous.
    """
    columns: dict[str, list[np.ndarray]] = {}
    first_label = ""
    for label, episode in episodes:
        arrays = _json_episode(label, episode)
        if not columns:
            columns, first_label = {key: [] for key in arrays}, label
        _check_like_first(label, arrays, first_label, {k: v[0] for k, v in columns.items() if v})
        for key, array in arrays.items():
            columns[key].append(array)
    if not columns:
        raise DataError("episodes", "none given: the dataset is empty")
    lengths = [len(obs) for obs in columns["observations"]]
    flat = {key: np.concatenate(parts) for key, parts in columns.items()}
    episode_ids = np.repeat(np.arange(len(lengths), dtype=np.int64), lengths)
    return build_demonstrations(**flat, episode_ids=episode_ids)


def _json_episode(label: str, episode: Any) -> dict[str, np.ndarray]:
    if not isinstance(episode, dict):
        raise DataError(label, f"must be a JSON object with {', '.join(JSON_EPISODE_FIELDS)}")
    unknown = sorted(set(episode) - set(JSON_EPISODE_FIELDS))
    if unknown:
        raise DataError(label, f"unknown field {unknown[0]!r}; allowed: {', '.join(JSON_EPISODE_FIELDS)}")
    if "observations" not in episode:
        raise DataError(label, "has no observations")
    arrays = {key: _json_array(label, key, value) for key, value in episode.items()}
    obs = arrays["observations"]
    if obs.ndim != 2 or len(obs) == 0:
        shape = "is empty" if obs.size == 0 else f"have shape {obs.shape}"
        raise DataError(label, f"observations {shape}; expected a non-empty list of rows")
    try:  # per-episode checks name the line; the concatenation is checked again later
        build_demonstrations(**arrays)
    except DataError as err:
        raise DataError(label, f"{err.field} {err.detail}") from None
    return arrays


def _json_array(label: str, key: str, value: Any) -> np.ndarray:
    try:
        array = np.asarray(value)
    except (ValueError, TypeError, OverflowError):
        raise DataError(label, f"{key} is ragged: its rows have different lengths") from None
    if array.dtype.kind == "O":
        raise DataError(label, f"{key} holds null, nested or mixed values; expected numbers")
    try:
        check_numeric(key, array.dtype)
    except DataError as err:
        raise DataError(label, f"{key} {err.detail}") from None
    return array


def _check_like_first(
    label: str, arrays: dict[str, np.ndarray], first_label: str, first: dict[str, np.ndarray]
) -> None:
    if not first:
        return
    if set(arrays) != set(first):
        differs = sorted(set(arrays) ^ set(first))[0]
        raise DataError(
            label,
            f"{'has' if differs in arrays else 'lacks'} {differs} unlike {first_label};"
            " every episode needs the same fields",
        )
    for key, array in arrays.items():
        if array.shape[1:] != first[key].shape[1:]:
            raise DataError(
                label,
                f"{key} rows have shape {array.shape[1:]} but {first_label}'s have"
                f" {first[key].shape[1:]}; episodes must have the same widths",
            )


# --- HDF5: Minari and robomimic -------------------------------------------------------------


@dataclass(frozen=True)
class _Part:
    """One HDF5 dataset feeding some columns of a field, from row ``start`` on."""

    path: str
    dataset: h5py.Dataset
    start: int = 0

    @property
    def width(self) -> int:
        return math.prod(self.dataset.shape[1:])


@dataclass(frozen=True)
class _Episode:
    name: str
    length: int
    fields: dict[str, list[_Part]]


def read_minari(path: str | Path) -> Demonstrations:
    """``episode_N`` groups: observations (T+1, ...) or a group of them, actions (T, ...)."""
    with _open_hdf5(path) as f:
        names = _numbered(f, "episode_")
        return _hdf5_demonstrations([_minari_episode(n, _group(f, n, n)) for n in names])


def read_robomimic(path: str | Path) -> Demonstrations:
    """``data/demo_N`` groups: obs/<key> (T, ...), actions (T, act_dim), rewards, dones."""
    with _open_hdf5(path) as f:
        data = _group(f, "data", "data")
        return _hdf5_demonstrations(
            [
                _robomimic_episode(f"data/{name}", _group(data, name, f"data/{name}"))
                for name in _numbered(data, "demo_")
            ]
        )


def _hdf5_layout(path: str | Path) -> str:
    with _open_hdf5(path) as f:
        data = f.get("data", getlink=True)
        if (
            isinstance(data, h5py.HardLink)
            and isinstance(f["data"], h5py.Group)
            and _numbered(f["data"], "demo_")
        ):
            return "robomimic"
        if _numbered(f, "episode_"):
            return "minari"
        keys = ", ".join(_names(f)[:10]) or "none"
    raise DataError(
        "file",
        f"is HDF5 but in neither the Minari layout (episode_N groups) nor the robomimic"
        f" layout (data/demo_N groups); top-level keys: {keys}",
    )


@contextmanager
def _open_hdf5(path: str | Path) -> Iterator[h5py.File]:
    """Read-only h5py.File; HDF5 I/O errors become DataError."""
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise DataError("file", f"is not a readable HDF5 file ({err}); is it truncated?") from err
    try:
        with f:
            yield f
    except DataError:
        raise
    except (OSError, RuntimeError, KeyError, ValueError, TypeError) as err:  # damaged metadata
        raise DataError("file", f"HDF5 data cannot be read ({err}); the file is corrupt") from err


def _names(group: h5py.Group) -> list[str]:
    """Member names in sorted order (a damaged file can yield undecodable bytes: skipped)."""
    return sorted(name for name in group.keys() if isinstance(name, str))


def _numbered(group: h5py.Group, prefix: str) -> list[str]:
    """Member names ``prefix<N>`` ordered by N numerically."""
    pattern = re.compile(re.escape(prefix) + r"(\d+)")
    found = [(int(m[1]), name) for name in _names(group) if (m := pattern.fullmatch(name))]
    return [name for _, name in sorted(found)]


def _child(group: h5py.Group, key: str, path: str) -> Any:
    """A member stored in this file: refuses soft/external links and external storage."""
    link = group.get(key, getlink=True)
    if link is None:
        raise DataError(path, "is missing")
    if not isinstance(link, h5py.HardLink):
        raise DataError(path, "is a link; only data stored in the file itself is read")
    node = group[key]
    if isinstance(node, h5py.Dataset) and (node.is_virtual or node.external):
        raise DataError(path, "refers to data outside the file, which is never read")
    return node


def _group(parent: h5py.Group, key: str, path: str) -> h5py.Group:
    node = _child(parent, key, path)
    if not isinstance(node, h5py.Group):
        raise DataError(path, "must be a group of datasets")
    return node


def _leaves(group: h5py.Group, key: str, path: str) -> list[_Part]:
    """A dataset, or every dataset under a group in sorted key order (dict spaces)."""
    node = _child(group, key, path)
    if not isinstance(node, h5py.Dataset | h5py.Group):
        raise DataError(path, "must be a dataset or a group of datasets")
    if isinstance(node, h5py.Dataset):
        if node.ndim == 0:
            raise DataError(path, "is a scalar; expected one row per step")
        check_numeric(path, node.dtype)
        return [_Part(path, node)]
    parts = [part for name in _names(node) for part in _leaves(node, name, f"{path}/{name}")]
    if not parts:
        raise DataError(path, "is an empty group")
    return parts


def _rows(parts: list[_Part]) -> int:
    """Common row count of the parts, naming the first one that differs."""
    first = parts[0]
    for part in parts[1:]:
        if part.dataset.shape[0] != first.dataset.shape[0]:
            raise DataError(
                part.path,
                f"has {part.dataset.shape[0]} rows but {first.path} has {first.dataset.shape[0]}",
            )
    return first.dataset.shape[0]


def _expect_rows(parts: list[_Part], steps: int, reason: str) -> None:
    for part in parts:
        if part.dataset.shape[0] != steps:
            raise DataError(part.path, f"has {part.dataset.shape[0]} rows but {reason}")


def _minari_episode(name: str, group: h5py.Group) -> _Episode:
    observations = _leaves(group, "observations", f"{name}/observations")
    steps = _rows(observations) - 1
    if steps < 1:
        raise DataError(name, "is empty: Minari stores T+1 observations for T >= 1 steps")
    fields = {
        "observations": observations,
        "next_observations": [_Part(p.path, p.dataset, 1) for p in observations],
    }
    for key, field in (("actions", "actions"), ("rewards", "rewards"),
                       ("terminations", "terminals"), ("truncations", "truncations")):  # fmt: skip
        if key in group:
            fields[field] = _leaves(group, key, f"{name}/{key}")
            _expect_rows(
                fields[field],
                steps,
                f"{name}/observations has {steps + 1}; Minari stores T+1 observations for T steps",
            )
    return _Episode(name, steps, fields)


def _robomimic_episode(name: str, group: h5py.Group) -> _Episode:
    fields = {"observations": _leaves(group, "obs", f"{name}/obs")}
    if "actions" in group:
        fields["actions"] = _leaves(group, "actions", f"{name}/actions")
    reference = "actions" if "actions" in fields else "observations"
    steps = _rows(fields[reference])
    if steps < 1:
        raise DataError(name, "is empty: it has no steps")
    for key, field in (
        ("next_obs", "next_observations"),
        ("rewards", "rewards"),
        ("dones", "terminals"),
    ):
        if key in group:
            fields[field] = _leaves(group, key, f"{name}/{key}")
    for parts in fields.values():
        _expect_rows(parts, steps, f"{name}/{reference} has {steps}; give one row per step")
    return _Episode(name, steps, fields)


def _hdf5_demonstrations(episodes: list[_Episode]) -> Demonstrations:
    if not episodes:
        raise DataError("file", "holds no episodes: the dataset is empty")
    if not all("next_observations" in e.fields for e in episodes):
        for episode in episodes:
            episode.fields.pop("next_observations", None)
    first = episodes[0]
    for episode in episodes[1:]:
        _check_same_layout(episode, first)
    total = sum(e.length for e in episodes)
    arrays = {key: _gather(episodes, key, total) for key in first.fields}
    for key in ("rewards", "terminals", "truncations"):
        if key in arrays:
            arrays[key] = arrays[key][:, 0] if arrays[key].shape[1] == 1 else arrays[key]
    if "actions" in arrays and arrays["actions"].dtype == np.int64:
        arrays["actions"] = arrays["actions"][:, 0]
    ids = np.repeat(np.arange(len(episodes), dtype=np.int64), [e.length for e in episodes])
    return build_demonstrations(**arrays, episode_ids=ids)


def _check_same_layout(episode: _Episode, first: _Episode) -> None:
    if set(episode.fields) != set(first.fields):
        key = sorted(set(episode.fields) ^ set(first.fields))[0]
        raise DataError(
            episode.name, f"{'has' if key in episode.fields else 'lacks'} {key} unlike {first.name}"
        )
    for key, parts in episode.fields.items():
        widths = _columns(episode, key)
        expected = _columns(first, key)
        if widths != expected:
            raise DataError(
                parts[0].path,
                f"has columns {widths} but {first.name} has {expected} (ragged episodes)",
            )


def _columns(episode: _Episode, key: str) -> list[tuple[str, int]]:
    """(path inside the episode, width) of each part of a field."""
    return [(p.path.removeprefix(episode.name + "/"), p.width) for p in episode.fields[key]]


def _gather(episodes: list[_Episode], key: str, total: int) -> np.ndarray:
    """Copy one field of every episode into a preallocated (total, width) array."""
    parts = episodes[0].fields[key]
    width = sum(p.width for p in parts)
    discrete = (
        key == "actions"
        and len(parts) == 1
        and all(is_discrete(e.fields[key][0].dataset.dtype, (e.length, width)) for e in episodes)
    )
    _check_size(key, (total, width), 8 if discrete else 4)
    out = np.empty((total, width), dtype=np.int64 if discrete else np.float32)
    row = 0
    for episode in episodes:
        column = 0
        for part in episode.fields[key]:
            _copy_rows(part, out[row : row + episode.length, column : column + part.width])
            column += part.width
        row += episode.length
    return out


def _copy_rows(part: _Part, region: np.ndarray) -> None:
    step = _rows_per_chunk(region)
    with np.errstate(over="ignore", invalid="ignore"):
        for a in range(0, len(region), step):
            b = min(a + step, len(region))
            region[a:b] = part.dataset[part.start + a : part.start + b].reshape(b - a, -1)
    check_finite(part.path, region, row_offset=part.start)
