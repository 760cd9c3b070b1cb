"""Observation windows of the families that condition on history (``act``, ``diffusion``).

A request (or a rollout) passes the current observations (B, obs_dim) and, separately,
the ``history`` (B, H, obs_dim) before them, oldest first; training windows are built the
same way by data preparation, the first observation repeated before an episode's start.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor

if TYPE_CHECKING:
    from learning.models.base import Batch


def observation_window(observations: Tensor, history: Tensor | None, length: int) -> Tensor:
    """(B, obs_dim) current and (B, length, obs_dim) past observations -> (B, length + 1, obs_dim).

    Oldest first, the current observation last. Without ``history`` (a first step, or a
    caller that keeps none) the current observation is repeated, as training pads the
    steps before an episode's start.
    """
    current = observations[:, None, :]  # (B, 1, obs_dim)
    if length == 0 or history is None:
        return current.expand(-1, length + 1, -1)
    if history.dim() != 3 or history.shape[1] != length or history.shape[0] != observations.shape[0]:
        raise ValueError(
            f"history: expected shape ({observations.shape[0]}, {length}, {observations.shape[1]}), "
            f"got {tuple(history.shape)}"
        )
    return torch.cat([history, current], dim=1)


def frame_window(frames: Tensor, history: Tensor | None, length: int) -> Tensor:
    """(B, H, W, C) current and (B, length, H, W, C) past frames -> (B, length + 1, H, W, C),
    as ``observation_window`` does for states (the current frame repeated without history)."""
    current = frames[:, None]  # (B, 1, H, W, C)
    if length == 0 or history is None:
        return current.expand(-1, length + 1, *frames.shape[1:])
    if history.shape != (frames.shape[0], length, *frames.shape[1:]):
        expected = (frames.shape[0], length, *frames.shape[1:])
        raise ValueError(f"image_history: expected shape {expected}, got {tuple(history.shape)}")
    return torch.cat([history, current], dim=1)


def window_batch(batch: Batch) -> tuple[Tensor, Tensor, Tensor]:
    """A one-member training batch as (B, H + 1, in) windows, (B, C, A) chunks and (B, C) mask.

    The loop hands a model with no history rows (E, B, in), and one with a chunk of 1
    (E, B, A) actions and no mask; this puts the window and chunk axes back.
    """
    window, actions = batch.observations[0], batch.actions[0]
    if window.dim() == 2:
        window = window[:, None]  # (B, 1, in)
    if actions.dim() == 2:
        actions = actions[:, None]  # (B, 1, A)
    if batch.mask is not None:
        mask = batch.mask[0]
    else:
        mask = torch.ones(actions.shape[:2], dtype=torch.bool, device=actions.device)
    return window, actions, mask
