"""What the continuous-action families share: standardisation buffers and input checks.

Every family model holds the statistics of its training rows as buffers (saved with the
weights): observations are standardised on the way in, actions are learnt standardised
and un-standardised on the way out. Batches handed to ``loss`` are already standardised
(preparation does it once for the whole dataset); ``predict`` takes raw observations.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class Standardized(nn.Module):
    """Observation and action statistics of one family model (buffers)."""

    observation_mean: Tensor  # (obs_dim,)
    observation_std: Tensor  # (obs_dim,)
    action_mean: Tensor  # (act_dim,)
    action_std: Tensor  # (act_dim,)

    def __init__(self, observation_dim: int, action_dim: int) -> None:
        super().__init__()
        if observation_dim < 1 or action_dim < 1:
            raise ValueError("observation_dim and action_dim must be >= 1")
        self.observation_dim, self.action_dim = observation_dim, action_dim
        self.register_buffer("observation_mean", torch.zeros(observation_dim))
        self.register_buffer("observation_std", torch.ones(observation_dim))
        self.register_buffer("action_mean", torch.zeros(action_dim))
        self.register_buffer("action_std", torch.ones(action_dim))

    def set_statistics(self, obs_mean: Tensor, obs_std: Tensor, act_mean: Tensor, act_std: Tensor) -> None:
        with torch.no_grad():
            self.observation_mean.copy_(obs_mean)
            self.observation_std.copy_(obs_std)
            self.action_mean.copy_(act_mean)
            self.action_std.copy_(act_std)

    def normalize_observations(self, observations: Tensor) -> Tensor:
        """(..., obs_dim) raw -> standardised."""
        return (observations - self.observation_mean) / self.observation_std

    def standardize_actions(self, actions: Tensor) -> Tensor:
        """(..., act_dim) env units -> standardised."""
        return (actions - self.action_mean) / self.action_std

    def unstandardize_actions(self, actions: Tensor) -> Tensor:
        """(..., act_dim) standardised -> env units."""
        return actions * self.action_std + self.action_mean


def observation_window(observations: Tensor, history: Tensor | None, length: int) -> Tensor:
    """(B, obs_dim) current and (B, length, obs_dim) past observations -> (B, length + 1, obs_dim).

    Oldest first, the current observation last. Without ``history`` (a first step, or a
    caller that keeps none) the current observation is repeated, which is how training
    pads the steps before an episode's start.
    """
    current = observations[:, None, :]  # (B, 1, obs_dim)
    if length == 0:
        return current
    if history is None:
        return current.expand(-1, length + 1, -1)
    if history.dim() != 3 or history.shape[1] != length or history.shape[0] != observations.shape[0]:
        raise ValueError(
            f"history: expected shape ({observations.shape[0]}, {length}, {observations.shape[1]}), "
            f"got {tuple(history.shape)}"
        )
    return torch.cat([history, current], dim=1)
