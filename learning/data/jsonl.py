"""JSON episodes: JSON Lines files (one episode object per line) and JSON request bodies.

Camera frames come as ``"images": {"<cam>": ["<base64 PNG or JPEG>", ...]}``, one per step;
they are decoded one at a time into staging files (``learning.data.frames``).
"""

from __future__ import annotations

import base64
import binascii
import codecs
import json
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import numpy as np

from learning.data.demonstrations import CAMERA_NAME, Demonstrations
from learning.data.formats import DataError, build_demonstrations, check_numeric, open_binary
from learning.data.frames import FrameFile, decode_image

JSON_EPISODE_FIELDS = ("observations", "actions", "rewards", "terminals", "truncations", "images")
"""Keys a JSON episode may hold; any other key is refused (it is usually a typo)."""


def read_jsonl(path: str | Path) -> Demonstrations:
    """One episode object per line; blank lines are skipped."""
    return episodes_to_demonstrations(_jsonl_episodes(path), staging=Path(path).parent)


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


def episodes_to_demonstrations(
    episodes: Iterable[tuple[str, Any]], staging: str | Path | None = None
) -> Demonstrations:
    """Concatenate (label, episode object) pairs; the label names the episode in errors.

    Discrete actions need every value to be a JSON integer or boolean; one float makes
    the actions continuous. Frames are staged in ``staging`` (default: the temp directory).
    """
    columns: dict[str, list[np.ndarray]] = {}
    first_label = ""
    with ExitStack() as stack:
        cameras: dict[str, FrameFile] = {}
        for label, episode in episodes:
            arrays = _json_episode(label, episode)
            if not columns:
                columns, first_label = {key: [] for key in arrays}, label
            _check_like_first(label, arrays, first_label, {k: v[0] for k, v in columns.items() if v})
            for key, array in arrays.items():
                columns[key].append(array)
            _stage_frames(label, episode.get("images"), len(arrays["observations"]), cameras, first_label,
                          lambda cam, shape: stack.enter_context(_growing(staging, cam, shape)))  # fmt: skip
        if not columns:
            raise DataError("episodes", "none given: the dataset is empty")
        images = {cam: frames.finish() for cam, frames in cameras.items()}
    lengths = [len(obs) for obs in columns["observations"]]
    flat = {key: np.concatenate(parts) for key, parts in columns.items()}
    episode_ids = np.repeat(np.arange(len(lengths), dtype=np.int64), lengths)
    return build_demonstrations(**flat, episode_ids=episode_ids, images=images)


def _growing(staging: str | Path | None, camera: str, shape: tuple[int, ...]) -> FrameFile:
    return FrameFile(staging or tempfile.gettempdir(), f"images.{camera}", (-1, *shape))  # type: ignore[arg-type]


def _stage_frames(label, images, steps, cameras, first_label, open_camera) -> None:  # type: ignore[no-untyped-def]
    """Decode an episode's base64 frames, one at a time, onto each camera's staging file."""
    images = images or {}
    if cameras and set(images) != set(cameras):
        camera = sorted(set(images) ^ set(cameras))[0]
        has = "has" if camera in images else "lacks"
        detail = f"{has} camera images.{camera} unlike {first_label}; every episode needs the same cameras"
        raise DataError(label, detail)
    for camera, frames in sorted(images.items()):
        where = f"{label} images.{camera}"
        if not isinstance(frames, list) or len(frames) != steps:
            got = f"{len(frames)} frames" if isinstance(frames, list) else "not a list"
            raise DataError(where, f"is {got}; expected {steps} base64 PNG/JPEG frames, one per step")
        for step, text in enumerate(frames):
            frame = _decode_frame(f"{where} step {step}", text)
            if camera not in cameras:
                cameras[camera] = open_camera(camera, frame.shape)
            expected = cameras[camera].shape[1:]
            if frame.shape != expected:
                detail = f"is {frame.shape}; the camera's frames are {expected}"
                raise DataError(f"{where} step {step}", detail)
            cameras[camera].append(frame[None])


def _decode_frame(where: str, text: Any) -> np.ndarray:
    if not isinstance(text, str):
        raise DataError(where, "must be a base64 string of a PNG or JPEG")
    try:
        payload = text.removeprefix("data:image/png;base64,").removeprefix("data:image/jpeg;base64,")
        data = base64.b64decode(payload, validate=True)
    except (binascii.Error, ValueError):
        raise DataError(where, "is not valid base64") from None
    return decode_image(data, where)


def _json_episode(label: str, episode: Any) -> dict[str, np.ndarray]:
    if not isinstance(episode, dict):
        raise DataError(label, f"must be a JSON object with {', '.join(JSON_EPISODE_FIELDS)}")
    unknown = sorted(set(episode) - set(JSON_EPISODE_FIELDS))
    if unknown:
        raise DataError(label, f"unknown field {unknown[0]!r}; allowed: {', '.join(JSON_EPISODE_FIELDS)}")
    images = episode.get("images")
    if images is not None:
        _check_cameras(label, images)
    if "observations" not in episode and not images:
        raise DataError(label, "has no observations")
    arrays = {key: _json_array(label, key, value) for key, value in episode.items() if key != "images"}
    if "observations" not in arrays:  # cameras only: an empty state per step
        steps = len(next(iter(images.values())))  # type: ignore[union-attr]
        arrays["observations"] = np.zeros((steps, 0), np.float32)
    elif images and arrays["observations"].ndim == 1 and arrays["observations"].size == 0:
        arrays["observations"] = np.zeros((0, 0), np.float32)
    obs = arrays["observations"]
    if obs.ndim != 2 or len(obs) == 0:
        shape = "is empty" if obs.size == 0 else f"have shape {obs.shape}"
        raise DataError(label, f"observations {shape}; expected a non-empty list of rows")
    try:  # per-episode checks name the line; the concatenation is checked again later
        if obs.shape[1] or not images:
            build_demonstrations(**arrays)  # type: ignore[arg-type]
    except DataError as err:
        raise DataError(label, f"{err.field} {err.detail}") from None
    return arrays


def _check_cameras(label: str, images: Any) -> None:
    if not isinstance(images, dict) or not images:
        raise DataError(label, 'images must be an object {"<camera>": [base64 frame, ...]}')
    for camera in images:
        if not CAMERA_NAME.fullmatch(camera):
            raise DataError(label, f"images.{camera}: camera names are 1-64 letters, digits, '_' or '-'")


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
