"""The one in-memory form of a demonstration dataset, whatever file it came from."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from learning.data.errors import DataError

CAMERA_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")
"""What a camera may be called (it becomes ``images_<cam>`` in files, ``images.<cam>`` in OIP)."""

ActionType = Literal["continuous", "discrete", "none"]


@dataclass(frozen=True)
class ActionSpec:
    """What the actions of a dataset or a policy look like."""

    type: ActionType
    """continuous (float vectors), discrete (integer ids) or none (observation-only data)."""
    dim: int = 0
    """Action vector length for continuous actions; 1 for discrete; 0 for none."""
    num_actions: int | None = None
    """Number of discrete actions (max id + 1, or the env's n); None otherwise."""
    low: list[float] | None = None
    """Per-dimension lower bound of continuous actions (env box, else data minimum)."""
    high: list[float] | None = None
    """Per-dimension upper bound of continuous actions (env box, else data maximum)."""

    def to_dict(self) -> dict:
        return {
            "type": self.type,
            "dim": self.dim,
            "num_actions": self.num_actions,
            "low": self.low,
            "high": self.high,
        }

    @classmethod
    def from_dict(cls, d: dict) -> ActionSpec:
        return cls(
            type=d["type"],
            dim=int(d.get("dim") or 0),
            num_actions=d.get("num_actions"),
            low=d.get("low"),
            high=d.get("high"),
        )


@dataclass(frozen=True)
class Demonstrations:
    """Transitions of one or more episodes, stored contiguously episode after episode.

    T is the number of transitions. Episode k occupies the rows where
    ``episode_ids == k``; ids run 0..num_episodes-1 in order. An observation is the state
    row plus one frame per camera (``images``); the state may be empty (obs_dim 0) when
    there are cameras.
    """

    observations: np.ndarray
    """(T, obs_dim) float32: the state part of each observation."""
    actions: np.ndarray | None
    """(T,) int64 for discrete, (T, act_dim) float32 for continuous, None for observation-only."""
    episode_ids: np.ndarray
    """(T,) int64, non-decreasing, starting at 0."""
    rewards: np.ndarray | None = None
    """(T,) float32, or None when the source had no rewards."""
    terminals: np.ndarray | None = None
    """(T,) bool: the episode ended in a terminal state at this step."""
    truncations: np.ndarray | None = None
    """(T,) bool: the episode was cut off (time limit) at this step."""
    next_observations: np.ndarray | None = None
    """(T, obs_dim) float32 where the source gave or implied them."""
    action_spec: ActionSpec = field(default_factory=lambda: ActionSpec("none"))
    """Kind, size and bounds of the actions."""
    images: dict[str, np.ndarray] = field(default_factory=dict)
    """Camera name -> (T, H, W, C) uint8 frames, C 1 or 3, rows aligned with ``observations``.
    Large frame arrays are read-only maps of a file (``learning.data.frames``), not copies."""

    def __post_init__(self) -> None:
        check_images(self.images, self.observations.shape[0])

    @property
    def image_shapes(self) -> dict[str, tuple[int, int, int]]:
        """Camera -> (H, W, C); ``{}`` without cameras."""
        return {cam: tuple(int(n) for n in frames.shape[1:]) for cam, frames in self.images.items()}  # type: ignore[misc]

    @property
    def num_transitions(self) -> int:
        return int(self.observations.shape[0])

    @property
    def observation_dim(self) -> int:
        return int(self.observations.shape[1])

    @property
    def num_episodes(self) -> int:
        return int(self.episode_ids[-1]) + 1 if self.num_transitions else 0

    def episode_slices(self) -> list[slice]:
        """Row ranges of each episode, in order."""
        bounds = np.flatnonzero(np.diff(self.episode_ids)) + 1
        starts = np.concatenate([[0], bounds])
        ends = np.concatenate([bounds, [self.num_transitions]])
        return [slice(int(s), int(e)) for s, e in zip(starts, ends, strict=True)]

    def episode_returns(self) -> np.ndarray | None:
        """(num_episodes,) float64 sums of rewards, or None without rewards."""
        if self.rewards is None:
            return None
        return np.bincount(
            self.episode_ids, weights=self.rewards.astype(np.float64), minlength=self.num_episodes
        )

    def episode_lengths(self) -> np.ndarray:
        return np.bincount(self.episode_ids, minlength=self.num_episodes)


def check_images(images: dict[str, np.ndarray], rows: int) -> None:
    """Refuse frames that are not (rows, H, W, C) uint8 with C 1 or 3, or a bad camera name."""
    for cam, frames in images.items():
        if not isinstance(cam, str) or not CAMERA_NAME.fullmatch(cam):
            raise DataError(
                f"images_{cam}", "is not a valid camera name: 1-64 letters, digits, '_' or '-', not"
                " starting with '_' or '-'"
            )  # fmt: skip
        field_name = f"images_{cam}"
        if not isinstance(frames, np.ndarray) or frames.dtype != np.uint8:
            dtype = getattr(frames, "dtype", type(frames).__name__)
            raise DataError(field_name, f"holds {dtype}; camera frames must be uint8 (0-255)")
        if frames.ndim != 4 or frames.shape[3] not in (1, 3):
            raise DataError(
                field_name, f"has shape {frames.shape}; expected (T, H, W, C) with C 1 (grey) or 3 (RGB)"
            )
        if frames.shape[1] < 1 or frames.shape[2] < 1:
            raise DataError(field_name, f"has empty frames of shape {frames.shape[1:]}")
        if frames.shape[0] != rows:
            detail = f"has {frames.shape[0]} frames but observations has {rows} rows; give one frame per row"
            raise DataError(field_name, detail)


def consecutive_pairs(demos: Demonstrations) -> tuple[np.ndarray, np.ndarray]:
    """Rows with a known successor and those successors: ((N,) int64, (N, obs_dim) float32).

    ``next_observations`` when the data has them; otherwise the next row of the same
    episode, so each episode's last step is dropped.
    """
    if demos.next_observations is not None:
        return np.arange(demos.num_transitions), demos.next_observations
    last_rows = np.array([s.stop - 1 for s in demos.episode_slices()], dtype=np.int64)
    rows = np.setdiff1d(np.arange(demos.num_transitions), last_rows)  # (N,)
    return rows, demos.observations[rows + 1]
