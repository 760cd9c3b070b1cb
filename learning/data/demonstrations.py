"""The one in-memory form of a demonstration dataset, whatever file it came from."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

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
    ``episode_ids == k``; ids run 0..num_episodes-1 in order.
    """

    observations: np.ndarray
    """(T, obs_dim) float32."""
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
