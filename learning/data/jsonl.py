"""JSON episodes: JSON Lines files (one episode object per line) and JSON request bodies."""

from __future__ import annotations

import codecs
import json
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from learning.data.demonstrations import Demonstrations
from learning.data.formats import DataError, build_demonstrations, check_numeric, open_binary

JSON_EPISODE_FIELDS = ("observations", "actions", "rewards", "terminals", "truncations")
"""Keys a JSON episode may hold; any other key is refused (it is usually a typo)."""


def read_jsonl(path: str | Path) -> Demonstrations:
    """One episode object per line; blank lines are skipped."""
    return episodes_to_demonstrations(_jsonl_episodes(path))


def _jsonl_episodes(path: str | Path) -> Iterator[tuple[str, Any]]:
    with open_binary(path) as f:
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
