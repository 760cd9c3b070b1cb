"""What every demonstration reader shares: :class:`DataError`, the size limits, the dtype and
value checks, and :func:`build_demonstrations`, which validates flat arrays into
:class:`Demonstrations`.

The readers build on this module: :mod:`learning.data.npz`, :mod:`learning.data.hdf5` (Minari and
robomimic) and :mod:`learning.data.jsonl`; :mod:`learning.data.detect` names a file's format.
Each reader turns a file into :class:`Demonstrations` or raises :class:`DataError`.

Large arrays are decoded in chunks straight into their final dtype (float32 / int64), so
parsing needs about one copy of the returned arrays, not of the source dtype on top.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import IO

import numpy as np

from learning.data.demonstrations import ActionSpec, Demonstrations
from learning.data.errors import DataError  # re-exported: the readers' and callers' import

MAX_OBSERVATION_DIM = 65_536
"""Widest accepted (flattened) observation: two 84x84x3 camera images fit."""
MAX_ACTION_DIM = 1_024
"""Widest accepted continuous action vector."""
MAX_NUM_ACTIONS = 10_000
"""Largest accepted discrete action id + 1 (it sizes the policy's output layer)."""
MAX_ARRAY_BYTES = 4 << 30
"""Largest single decoded array; refuses decompression bombs before allocating."""
CHUNK_BYTES = 1 << 22
"""Bytes decoded or scanned at a time by the chunked readers and checks."""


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
    step = rows_per_chunk(array)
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


def rows_per_chunk(array: np.ndarray) -> int:
    """Rows of ``array`` that make about CHUNK_BYTES (at least one)."""
    row_bytes = array.itemsize * math.prod(array.shape[1:])
    return max(1, CHUNK_BYTES // max(1, row_bytes))


def check_size(field: str, shape: tuple[int, ...], itemsize: int) -> None:
    """Refuse an array whose declared size is over MAX_ARRAY_BYTES, before allocating it."""
    if math.prod(shape) * itemsize > MAX_ARRAY_BYTES:
        raise DataError(field, f"declares shape {shape}, over the {MAX_ARRAY_BYTES >> 30} GiB limit")


def open_binary(path: str | Path) -> IO[bytes]:
    """The file opened for binary reading; an unreadable path becomes DataError."""
    try:
        return open(path, "rb")
    except OSError as err:
        raise DataError("file", f"cannot be read ({err.strerror})") from err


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
    images: dict[str, np.ndarray] | None = None,
) -> Demonstrations:
    """Validate flat per-transition arrays of any numeric dtype and convert them.

    Episodes come from ``episode_ids``, else ``episode_starts``, else the rows where
    ``terminals | truncations`` is set, else the whole dataset is one episode. ``images``
    (camera -> (T, H, W, C) uint8) are checked, not copied; with cameras the state may have
    0 columns.
    """
    obs = _observations("observations", observations, cameras=bool(images))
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
        images=dict(images or {}),
    )


def _observations(field: str, array: np.ndarray, cameras: bool = False) -> np.ndarray:
    if array.ndim != 2:
        raise DataError(
            field,
            f"must be 2-D (T, obs_dim), one row per transition; got shape {array.shape}"
            " (store scalar observations as (T, 1); flatten images with reshape(T, -1))",
        )
    if array.shape[0] == 0:
        raise DataError(field, "is empty: the dataset has no transitions")
    if not (0 if cameras else 1) <= array.shape[1] <= MAX_OBSERVATION_DIM:
        least = "0 (with cameras)" if cameras else "1 (0 only with cameras)"
        raise DataError(field, f"has {array.shape[1]} features; {least} to {MAX_OBSERVATION_DIM} allowed")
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
