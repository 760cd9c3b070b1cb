"""Demonstration datasets in and out: load any accepted format, save the canonical .npz.

The entry point the services call. Parsing lives in the reader modules (``npz``, ``hdf5``,
``jsonl``; shared checks in :mod:`learning.data.formats`); statistics and advice in
:mod:`learning.data.quality`; the check against an environment in
:mod:`learning.envs.compatibility`. Every rejection is a :class:`DataError` naming the field.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from numbers import Integral
from pathlib import Path
from typing import Any

import numpy as np

from learning.data.archive import ArchiveLimits
from learning.data.demonstrations import Demonstrations
from learning.data.detect import detect_format
from learning.data.formats import DataError
from learning.data.hdf5 import read_minari, read_robomimic
from learning.data.jsonl import episodes_to_demonstrations, read_jsonl
from learning.data.lerobot import read_lerobot
from learning.data.npz import IMAGES_PREFIX, read_npz, write_npz

_READERS = {"npz": read_npz, "minari": read_minari, "robomimic": read_robomimic, "jsonl": read_jsonl}


def load_demonstrations(
    path: str | Path, archive_limits: ArchiveLimits | None = None
) -> tuple[Demonstrations, str]:
    """Parse a file of any accepted format; returns the demonstrations and the format name.

    Camera frames are staged next to ``path`` and come back mapped read-only (nothing is
    left there); ``archive_limits`` bound what a LeRobotDataset archive may unpack to."""
    fmt = detect_format(path)
    try:
        if fmt == "lerobot":
            return read_lerobot(path, archive_limits), fmt
        return _READERS[fmt](path), fmt
    except MemoryError:
        raise DataError("file", "is too large to load into memory") from None


def demonstrations_from_episodes(episodes: list[dict]) -> Demonstrations:
    """The JSON request body form: a list of JSON Lines style episode objects."""
    if not isinstance(episodes, list):
        raise DataError("episodes", "must be a list of episode objects")
    return episodes_to_demonstrations((f"episodes[{i}]", e) for i, e in enumerate(episodes))


def save_canonical(demos: Demonstrations, path: str | Path) -> None:
    """Write the canonical uncompressed .npz that ``load_demonstrations`` reads back exactly:
    the same arrays always give the same bytes (so the same sha256), camera frames as
    ``images_<cam>`` uint8 members, copied block by block."""
    arrays: dict[str, Any] = {"observations": demos.observations, "episode_ids": demos.episode_ids}
    optional = {
        "actions": demos.actions,
        "rewards": demos.rewards,
        "terminals": demos.terminals,
        "truncations": demos.truncations,
        "next_observations": demos.next_observations,
    }
    arrays |= {name: array for name, array in optional.items() if array is not None}
    spec = demos.action_spec
    if spec.type == "discrete" and spec.num_actions is not None:
        arrays["num_actions"] = np.asarray(spec.num_actions, dtype=np.int64)
    if spec.type == "continuous" and spec.low is not None and spec.high is not None:
        arrays["action_low"] = np.asarray(spec.low, dtype=np.float64)
        arrays["action_high"] = np.asarray(spec.high, dtype=np.float64)
    arrays |= {IMAGES_PREFIX + cam: frames for cam, frames in sorted(demos.images.items())}
    write_npz(path, arrays)


def validate_goal_dims(goal_dims: str | Sequence[int] | None, observation_dim: int) -> list[int]:
    """Parse "0,3,4" or [0, 3, 4] into distinct observation indices, in the given order."""
    if goal_dims is None or (isinstance(goal_dims, str) and not goal_dims.strip()):
        return []
    items = goal_dims.split(",") if isinstance(goal_dims, str) else list(goal_dims)
    dims = [_goal_index(item) for item in items]
    for dim in dims:
        if not 0 <= dim < observation_dim:
            raise DataError(
                "goal_dims", f"index {dim} is out of range: observations have dims 0 to"
                f" {observation_dim - 1}",
            )  # fmt: skip
    repeated = [d for i, d in enumerate(dims) if d in dims[:i]]
    if repeated:
        raise DataError("goal_dims", f"index {repeated[0]} appears more than once")
    if len(dims) == observation_dim:
        raise DataError("goal_dims", "covers every observation dim; leave some for the state")
    return dims


def _goal_index(item: Any) -> int:
    if isinstance(item, str) and re.fullmatch(r"\s*[+-]?[0-9]+\s*", item):
        return int(item)
    if isinstance(item, Integral) and not isinstance(item, bool | np.bool_):
        return int(item)
    raise DataError("goal_dims", f"{item!r} is not an integer index; use e.g. 0,3,4")
