"""``gmm``: an (ensemble) MLP whose head is a mixture of K diagonal Gaussians (robomimic's BC-GMM).

The head outputs, per member, K mixture logits, K means and K log-stds over the
standardised action. Training minimises the negative log-likelihood of the demonstrated
action, so two ways of acting in one state stay two modes instead of being averaged.

Predict: an ensemble is one pooled mixture of E*K components (weight pi/E each).
The action is the most likely component's mean (deterministic), or, given a generator,
a sample of the pooled mixture. Uncertainty: the pooled mixture's std per action
dimension and the component weights.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from learning.models.mlp import EnsembleMLP
from learning.models.normalization import Standardized
from learning.train.config import _check_int

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
"""Component log-stds (standardised units) are squashed into this range."""
MAX_MODES = 32


@dataclass(frozen=True)
class GMMConfig:
    """Options of the ``gmm`` family (the MLP trunk uses the common hidden_dims/activation)."""

    num_modes: int = 5
    """Mixture components K per ensemble member."""

    def __post_init__(self) -> None:
        _check_int("num_modes", self.num_modes, 1, MAX_MODES)


class GMMPolicy(Standardized):
    """Observation -> mixture of ``num_modes`` diagonal Gaussians over the action, per member."""

    def __init__(
        self,
        *,
        observation_dim: int,
        action_dim: int,
        num_modes: int = 5,
        hidden_dims: Sequence[int] = (256, 256),
        activation: str = "relu",
        ensemble_size: int = 1,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__(observation_dim, action_dim)
        self.num_modes, self.ensemble_size = num_modes, ensemble_size
        self.mlp = EnsembleMLP(
            ensemble_size=ensemble_size,
            input_dim=observation_dim,
            output_dim=num_modes * (1 + 2 * action_dim),
            hidden_dims=hidden_dims,
            activation=activation,
            generator=generator,
        )

    def mixture(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(E, B, obs_dim) or (B, obs_dim) standardised -> log-weights (E, B, K), means and
        log-stds (E, B, K, A), in standardised action units."""
        out = self.mlp(x)  # (E, B, K * (1 + 2A))
        e, b = out.shape[:2]
        k, a = self.num_modes, self.action_dim
        logits = out[..., :k]  # (E, B, K)
        means = out[..., k : k + k * a].reshape(e, b, k, a)
        raw = out[..., k + k * a :].reshape(e, b, k, a)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(raw) + 1)
        return torch.log_softmax(logits, dim=-1), means, log_std

    def loss(self, observations: Tensor, actions: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        """Mean NLL of standardised actions (E, B, A) given standardised observations (E, B, obs_dim),
        summed over members (each member's own batch, e.g. a bootstrap draw)."""
        log_w, means, log_std = self.mixture(observations)
        z = (actions[:, :, None, :] - means) * torch.exp(-log_std)  # (E, B, K, A)
        log_normal = -0.5 * z.square() - log_std - 0.5 * math.log(2 * math.pi)
        log_p = torch.logsumexp(log_w + log_normal.sum(dim=-1), dim=-1)  # (E, B)
        nll = -log_p.mean(dim=1)  # (E,)
        return nll.sum(), {"nll": nll.detach().mean()}

    def predict(self, observations: Tensor, generator: torch.Generator | None = None) -> dict[str, Tensor]:
        """Raw (B, obs_dim) -> ``actions`` (B, A), ``std`` (B, A), ``mode_weights`` (B, E*K).

        Without ``generator`` the action is the mean of the most likely component; with one,
        a sample of the pooled mixture drawn from it.
        """
        log_w, means, log_std = self.mixture(self.normalize_observations(observations))
        e, b, k, a = means.shape
        weights = (log_w.exp() / e).permute(1, 0, 2).reshape(b, e * k)  # (B, E*K) pooled
        means = means.permute(1, 0, 2, 3).reshape(b, e * k, a)  # (B, E*K, A)
        stds = log_std.exp().permute(1, 0, 2, 3).reshape(b, e * k, a)
        if generator is None:
            pick = weights.argmax(dim=-1)  # (B,)
            chosen = means[torch.arange(b), pick]  # (B, A)
        else:
            pick = torch.multinomial(weights, 1, generator=generator)[:, 0]  # (B,)
            noise = torch.randn(b, a, generator=generator)
            chosen = means[torch.arange(b), pick] + stds[torch.arange(b), pick] * noise
        mean = (weights[..., None] * means).sum(dim=1)  # (B, A) mixture mean
        second = (weights[..., None] * (stds.square() + means.square())).sum(dim=1)
        spread = (second - mean.square()).clamp_min(0).sqrt() * self.action_std  # (B, A)
        return {"actions": self.unstandardize_actions(chosen), "std": spread, "mode_weights": weights}
