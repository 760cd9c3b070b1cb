"""HDF5 demonstrations in the Minari layout (``episode_N`` groups) or the robomimic layout
(``data/demo_N`` groups; ``obs/<cam>_image`` uint8 (N, H, W, C) keys are camera ``<cam>``).

HDF5 is read only through hard links to data stored inside the file (no external links,
external storage or virtual datasets, which could pull in other files on the server).
Each field is copied episode by episode, in chunks, into one preallocated array; camera
frames into a staging file next to the upload (``learning.data.frames``).
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from dataclasses import field as dataclass_field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from learning.data.demonstrations import CAMERA_NAME, Demonstrations
from learning.data.formats import (
    CHUNK_BYTES,
    DataError,
    build_demonstrations,
    check_finite,
    check_numeric,
    check_size,
    is_discrete,
    rows_per_chunk,
)
from learning.data.frames import FrameFile

IMAGE_SUFFIX = "_image"
"""robomimic's name ending for camera observations: ``obs/agentview_image`` is camera ``agentview``."""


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
    images: dict[str, _Part] = dataclass_field(default_factory=dict)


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
            ],
            staging=Path(path).parent,
        )


def hdf5_layout(path: str | Path) -> str:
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
    state, images = _split_cameras(_leaves(group, "obs", f"{name}/obs"))
    fields = {"observations": state}
    if "actions" in group:
        fields["actions"] = _leaves(group, "actions", f"{name}/actions")
    reference = "actions" if "actions" in fields else "observations"
    reference_parts = fields[reference] or list(images.values())
    steps = _rows(reference_parts)
    if steps < 1:
        raise DataError(name, "is empty: it has no steps")
    for key, target in (("rewards", "rewards"), ("dones", "terminals")):
        if key in group:
            fields[target] = _leaves(group, key, f"{name}/{key}")
    if "next_obs" in group and state:
        fields["next_observations"] = _split_cameras(_leaves(group, "next_obs", f"{name}/next_obs"))[0]
    for parts in [*fields.values(), list(images.values())]:
        _expect_rows(parts, steps, f"{reference_parts[0].path} has {steps}; give one row per step")
    return _Episode(name, steps, fields, images)


def _split_cameras(parts: list[_Part]) -> tuple[list[_Part], dict[str, _Part]]:
    """State parts (sorted key order) and camera -> its ``<cam>_image`` uint8 (N, H, W, C) part."""
    state, images = [], {}
    for part in parts:
        key = part.path.rsplit("/", 1)[-1]
        if not key.endswith(IMAGE_SUFFIX):
            state.append(part)
            continue
        camera = key.removesuffix(IMAGE_SUFFIX)
        if part.dataset.dtype != np.uint8 or part.dataset.ndim != 4 or part.dataset.shape[3] not in (1, 3):
            raise DataError(
                part.path,
                f"is {part.dataset.dtype} {part.dataset.shape}; frames must be uint8 (N, H, W, C), C 1 or 3",
            )
        if not CAMERA_NAME.fullmatch(camera):
            raise DataError(part.path, f"names camera {camera!r}: 1-64 letters, digits, '_' or '-'")
        images[camera] = part
    return state, images


def _hdf5_demonstrations(episodes: list[_Episode], staging: Path | None = None) -> Demonstrations:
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
    images = {cam: _gather_frames(episodes, cam, total, staging or Path(".")) for cam in first.images}
    return build_demonstrations(**arrays, episode_ids=ids, images=images)


def _gather_frames(episodes: list[_Episode], camera: str, total: int, staging: Path) -> np.ndarray:
    """Copy one camera of every episode, in chunks, into a staged (total, H, W, C) array."""
    height, width, channels = episodes[0].images[camera].dataset.shape[1:]
    shape = (height, width, channels)
    with FrameFile(staging, f"obs/{camera}{IMAGE_SUFFIX}", (total, height, width, channels)) as frames:
        for episode in episodes:
            part = episode.images[camera]
            step = max(1, CHUNK_BYTES // math.prod(shape))
            for start in range(0, episode.length, step):
                frames.append(part.dataset[start : min(start + step, episode.length)])
        return frames.finish()


def _check_same_layout(episode: _Episode, first: _Episode) -> None:
    if set(episode.images) != set(first.images):
        camera = sorted(set(episode.images) ^ set(first.images))[0]
        has = "has" if camera in episode.images else "lacks"
        raise DataError(episode.name, f"{has} camera obs/{camera}{IMAGE_SUFFIX} unlike {first.name}")
    for camera, part in episode.images.items():
        if part.dataset.shape[1:] != first.images[camera].dataset.shape[1:]:
            expected = first.images[camera].dataset.shape[1:]
            detail = f"frames are {part.dataset.shape[1:]} but {first.name}'s are {expected}"
            raise DataError(part.path, detail + ": a camera keeps one size")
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
    check_size(key, (total, width), 8 if discrete else 4)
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
    step = rows_per_chunk(region)
    with np.errstate(over="ignore", invalid="ignore"):
        for a in range(0, len(region), step):
            b = min(a + step, len(region))
            region[a:b] = part.dataset[part.start + a : part.start + b].reshape(b - a, -1)
    check_finite(part.path, region, row_offset=part.start)
