"""What a rollout shows its policy at one vector step: ``Observed``.

A policy that wants more than the state vector (camera frames, or, for an expert, the
underlying env's full observation) implements ``act_observed(observed) -> actions``;
``learning.envs.rollout.episode_policy`` prefers it over ``act_episodes`` and a plain call.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Observed:
    """One row per running episode."""

    observations: np.ndarray
    """(n, state_dim) float32: the state a policy sees (state_dim 0 for a pixel env without one)."""
    episode_ids: np.ndarray
    """(n,) int64: each row's episode index."""
    images: dict[str, np.ndarray] = field(default_factory=dict)
    """Camera -> (n, H, W, C) uint8 current frames; ``{}`` for a state env."""
    privileged: np.ndarray | None = None
    """(n, P) float32: a pixel env's underlying full observation (experts act on it); None
    where the observations are the full observation already."""

    @property
    def full(self) -> np.ndarray:
        """The env's full observation: ``privileged``, else ``observations``."""
        return self.observations if self.privileged is None else self.privileged
