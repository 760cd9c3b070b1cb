"""``act``: a small transformer that predicts a chunk of future actions (ACT, Zhao et al. 2023).

Tokens: the current observation and ``history`` past ones (each projected to ``d_model``,
plus a learnt position embedding), an optional CVAE latent token, and ``chunk_size``
learnt action queries; one transformer encoder runs over all of them and the query
outputs are read out as the chunk (DETR-style, without a separate decoder stack).
Loss: L1 on the standardised chunk, masked where the chunk runs past the episode's end.

With ``cvae`` a small MLP encodes (observations, demonstrated chunk) into a Gaussian
latent during training (KL to N(0, I) weighted by ``kl_weight``, as in ACT); at predict
time the latent is the prior's mean, 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from learning.models.normalization import Standardized, observation_window
from learning.train.config import _check_bool, _check_int, _check_real, _fail

MAX_CHUNK = 100
MAX_HISTORY = 32


@dataclass(frozen=True)
class ACTConfig:
    """Options of the ``act`` family; sizes default to the ``standard`` preset's."""

    chunk_size: int = 10
    """Future actions predicted per observation."""
    history: int = 0
    """Past observations the transformer sees next to the current one."""
    d_model: int = 64
    """Token width."""
    num_layers: int = 2
    """Transformer encoder layers."""
    num_heads: int = 4
    """Attention heads (must divide d_model)."""
    feedforward_dim: int = 256
    """Hidden width of each layer's feed-forward block."""
    cvae: bool = False
    """Condition on a CVAE latent (ACT's style variable); 0 at predict time."""
    latent_dim: int = 16
    """Size of the CVAE latent."""
    kl_weight: float = 10.0
    """Weight of the KL term with cvae."""
    execute_steps: int = 1
    """Default receding horizon of evaluations (actions per chunk before re-planning)."""
    temporal_ensemble: float | None = 0.01
    """Default ACT temporal-ensembling weight of evaluations; null uses execute_steps."""

    def __post_init__(self) -> None:
        _check_int("chunk_size", self.chunk_size, 1, MAX_CHUNK)
        _check_int("history", self.history, 0, MAX_HISTORY)
        _check_int("d_model", self.d_model, 8, 1024)
        _check_int("num_layers", self.num_layers, 1, 12)
        _check_int("num_heads", self.num_heads, 1, 64)
        if self.d_model % self.num_heads:
            _fail("num_heads", f"a divisor of d_model {self.d_model}", self.num_heads)
        _check_int("feedforward_dim", self.feedforward_dim, 8, 8192)
        _check_bool("cvae", self.cvae)
        _check_int("latent_dim", self.latent_dim, 1, 256)
        _check_real("kl_weight", self.kl_weight, 0.0)
        _check_int("execute_steps", self.execute_steps, 1, self.chunk_size)
        if self.temporal_ensemble is not None:
            _check_real("temporal_ensemble", self.temporal_ensemble, 0.0, 10.0, high_open=False)


class ACTPolicy(Standardized):
    """(current + ``history`` observations) -> (``chunk_size``, act_dim) actions."""

    def __init__(
        self,
        *,
        observation_dim: int,
        action_dim: int,
        chunk_size: int = 10,
        history: int = 0,
        d_model: int = 64,
        num_layers: int = 2,
        num_heads: int = 4,
        feedforward_dim: int = 256,
        dropout: float = 0.0,
        cvae: bool = False,
        latent_dim: int = 16,
        kl_weight: float = 10.0,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__(observation_dim, action_dim)
        self.chunk_size, self.history, self.cvae = chunk_size, history, cvae
        self.latent_dim, self.kl_weight = latent_dim, kl_weight
        with torch.random.fork_rng(enabled=generator is not None):
            if generator is not None:  # nn init draws from the global RNG
                torch.manual_seed(int(torch.randint(2**62, (1,), generator=generator)))
            self.observation_in = nn.Linear(observation_dim, d_model)
            self.positions = nn.Parameter(0.02 * torch.randn(history + 1 + int(cvae), d_model))
            self.queries = nn.Parameter(0.02 * torch.randn(chunk_size, d_model))
            layer = nn.TransformerEncoderLayer(
                d_model, num_heads, feedforward_dim, dropout, batch_first=True, norm_first=True
            )
            self.encoder = nn.TransformerEncoder(layer, num_layers, enable_nested_tensor=False)
            self.norm = nn.LayerNorm(d_model)
            self.action_out = nn.Linear(d_model, action_dim)
            if cvae:
                self.latent_in = nn.Linear(latent_dim, d_model)
                width = (history + 1) * observation_dim + chunk_size * action_dim
                self.posterior = nn.Sequential(
                    nn.Linear(width, 256),
                    nn.ReLU(),
                    nn.Linear(256, 256),
                    nn.ReLU(),
                    nn.Linear(256, 2 * latent_dim),
                )

    def decode(self, window: Tensor, latent: Tensor | None) -> Tensor:
        """Standardised (B, H+1, obs_dim) window [+ (B, latent_dim)] -> (B, C, A) standardised chunk."""
        tokens = self.observation_in(window)  # (B, H+1, d)
        if self.cvae:
            assert latent is not None
            tokens = torch.cat([self.latent_in(latent)[:, None, :], tokens], dim=1)  # (B, 1+H+1, d)
        tokens = tokens + self.positions
        queries = self.queries.expand(window.shape[0], -1, -1)  # (B, C, d)
        out = self.encoder(torch.cat([tokens, queries], dim=1))  # (B, T + C, d)
        return self.action_out(self.norm(out[:, -self.chunk_size :]))  # (B, C, A)

    def loss(self, window: Tensor, actions: Tensor, mask: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        """Standardised window (B, H+1, obs_dim), chunk (B, C, A), validity mask (B, C) -> loss."""
        latent, kl = None, None
        if self.cvae:
            stats = self.posterior(torch.cat([window.flatten(1), (actions * mask[..., None]).flatten(1)], 1))
            mu, log_var = stats.chunk(2, dim=-1)  # (B, latent_dim) each
            latent = mu + torch.exp(0.5 * log_var) * torch.randn_like(mu)
            kl = (-0.5 * (1 + log_var - mu.square() - log_var.exp()).sum(dim=-1)).mean()
        chunk = self.decode(window, latent)
        weights = mask[..., None].to(chunk.dtype)  # (B, C, 1)
        l1 = ((chunk - actions).abs() * weights).sum() / (weights.sum() * self.action_dim).clamp_min(1.0)
        metrics = {"l1": l1.detach()}
        if kl is None:
            return l1, metrics
        metrics["kl"] = kl.detach()
        return l1 + self.kl_weight * kl, metrics

    def predict(self, observations: Tensor, history: Tensor | None = None) -> dict[str, Tensor]:
        """Raw (B, obs_dim) [+ (B, H, obs_dim)] -> ``action_chunks`` (B, C, A), ``actions`` (B, A)."""
        window = self.normalize_observations(observation_window(observations, history, self.history))
        latent = torch.zeros(window.shape[0], self.latent_dim) if self.cvae else None
        chunk = self.unstandardize_actions(self.decode(window, latent))  # (B, C, A)
        return {"actions": chunk[:, 0], "action_chunks": chunk}
