"""The normalisation every family shares: raw observations/goals -> network inputs, and
continuous actions <-> standardised units (optionally tanh-squashed into the action box).

Data preparation fills the statistics from the training rows; they are saved with the
weights (buffers), so a served policy normalises exactly as in training.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from learning.data.demonstrations import ActionSpec
from learning.spec import PolicySpec


class Normalizer(nn.Module):
    """Kept-observation index (``observation_mask`` removed), goal columns, input
    standardisation, and for continuous actions their standardisation and bounds."""

    observation_index: Tensor  # (kept,) int64
    goal_index: Tensor  # (goal_dim,) int64
    input_mean: Tensor  # (input_dim,)
    input_std: Tensor  # (input_dim,)
    action_mean: Tensor  # (act_dim,), continuous only
    action_std: Tensor  # (act_dim,), continuous only
    action_low: Tensor  # (act_dim,), bounded only
    action_high: Tensor  # (act_dim,), bounded only

    def __init__(
        self,
        *,
        observation_dim: int,
        action: ActionSpec,
        goal_dims: tuple[int, ...] = (),
        observation_mask: tuple[int, ...] = (),
        bound_actions: bool = False,
        cameras: bool = False,
    ) -> None:
        super().__init__()
        if action.type not in ("continuous", "discrete"):
            raise ValueError(f"action.type: must be continuous | discrete, got {action.type!r}")
        self.discrete = action.type == "discrete"
        self.bounded = bound_actions and not self.discrete
        masked = set(observation_mask)
        kept = [i for i in range(observation_dim) if i not in masked]
        self.register_buffer("observation_index", torch.tensor(kept, dtype=torch.int64))
        self.register_buffer("goal_index", torch.tensor(list(goal_dims), dtype=torch.int64))
        self.observation_features = len(kept)
        self.goal_dim = len(goal_dims)
        self.input_dim = len(kept) + self.goal_dim
        self.action_dim = 1 if self.discrete else action.dim
        self.output_dim = int(action.num_actions or 0) if self.discrete else action.dim
        if (self.input_dim < 1 and not cameras) or self.output_dim < 1:
            raise ValueError("observation_mask: no input features left, or no action outputs")
        self.register_buffer("input_mean", torch.zeros(self.input_dim))
        self.register_buffer("input_std", torch.ones(self.input_dim))
        if not self.discrete:
            self.register_buffer("action_mean", torch.zeros(self.output_dim))
            self.register_buffer("action_std", torch.ones(self.output_dim))
        if self.bounded:
            self.register_buffer("action_low", torch.tensor(action.low, dtype=torch.float32))
            self.register_buffer("action_high", torch.tensor(action.high, dtype=torch.float32))

    @classmethod
    def of(cls, spec: PolicySpec, *, bound_actions: bool = False) -> Normalizer:
        """The normaliser of a policy spec (with cameras, the state may be empty)."""
        return cls(
            observation_dim=spec.observation_dim,
            action=spec.action,
            goal_dims=spec.goal_dims,
            observation_mask=spec.observation_mask,
            bound_actions=bound_actions,
            cameras=bool(spec.images),
        )

    @property
    def goal_conditioned(self) -> bool:
        return self.goal_dim > 0

    def inputs(self, observations: Tensor, goals: Tensor | None = None) -> Tensor:
        """(..., obs_dim) observations and (..., goal_dim) goals -> (..., input_dim) inputs."""
        x = observations.index_select(-1, self.observation_index)  # (..., kept)
        if self.goal_conditioned:
            assert goals is not None, "goal-conditioned model needs goals"
            x = torch.cat([x, goals], dim=-1)  # (..., kept + goal_dim)
        return (x - self.input_mean) / self.input_std

    def standardize_actions(self, actions: Tensor) -> Tensor:
        """Continuous (..., act_dim) env-unit actions -> standardised units."""
        return (actions - self.action_mean) / self.action_std

    def standardized(self, z: Tensor) -> tuple[Tensor, Tensor | None]:
        """A continuous head's raw output z -> (s in standardised units, ds/dz or None).

        Unbounded: s is z itself. Bounded: s = tanh(z) mapped into the box, in standardised
        units, and ds/dz = the mapping's slope (hand-written backward passes use it).
        """
        if not self.bounded:
            return z, None
        half = (self.action_high - self.action_low) / (2 * self.action_std)  # (act_dim,)
        offset = ((self.action_high + self.action_low) / 2 - self.action_mean) / self.action_std
        t = torch.tanh(z)
        return offset + half * t, half * (1 - t * t)

    def to_env(self, z: Tensor) -> Tensor:
        """A continuous head's raw output z -> actions in env units (tanh into the box if bounded)."""
        if self.bounded:
            mid = (self.action_high + self.action_low) / 2
            half = (self.action_high - self.action_low) / 2
            return mid + half * torch.tanh(z)
        return z * self.action_std + self.action_mean
