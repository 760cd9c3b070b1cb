"""``diffusion``: a denoiser over an action chunk, conditioned on recent observations
(Diffusion Policy, Chi et al. 2023, with an MLP denoiser for low-dimensional states).

Training is DDPM's: a chunk of ``horizon`` standardised actions x0 is noised to
x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps for a random t of ``diffusion_steps``
(squared-cosine schedule) and the MLP learns eps from (x_t, t, observations). Chunks that
run past an episode's end repeat its last action, as Diffusion Policy pads them.

Predict is DDIM (eta = 0) over ``sampling_steps`` evenly spaced steps, from noise drawn
with the caller's generator: the same generator seed gives the same chunk. ``num_samples``
chunks are drawn in one batched pass; the first is the answer and their spread per
action dimension is the uncertainty.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from learning.models.normalization import Standardized, observation_window
from learning.train.config import _check_int, _check_real, _fail

TIME_FEATURES = 32
"""Sinusoidal features of the diffusion step fed to the denoiser."""
CLIP = 5.0
"""Predicted clean chunks are clipped to +-CLIP standardised units at every DDIM step."""
MAX_HORIZON = 64
MAX_HISTORY = 32


@dataclass(frozen=True)
class DiffusionConfig:
    """Options of the ``diffusion`` family (the denoiser MLP uses the common hidden_dims)."""

    horizon: int = 8
    """Actions per denoised chunk."""
    history: int = 1
    """Past observations the denoiser is conditioned on, next to the current one."""
    diffusion_steps: int = 100
    """DDPM noise levels in training."""
    sampling_steps: int = 10
    """DDIM steps at predict time (<= diffusion_steps)."""
    num_samples: int = 8
    """Chunks drawn per observation at predict time; their spread is the uncertainty."""
    execute_steps: int = 4
    """Default receding horizon of evaluations (actions per chunk before re-planning)."""
    temporal_ensemble: float | None = None
    """Default ACT-style temporal ensembling weight of evaluations; null uses execute_steps."""

    def __post_init__(self) -> None:
        _check_int("horizon", self.horizon, 1, MAX_HORIZON)
        _check_int("history", self.history, 0, MAX_HISTORY)
        _check_int("diffusion_steps", self.diffusion_steps, 2, 1000)
        _check_int("sampling_steps", self.sampling_steps, 1, 1000)
        if self.sampling_steps > self.diffusion_steps:
            _fail("sampling_steps", f"at most diffusion_steps ({self.diffusion_steps})", self.sampling_steps)
        _check_int("num_samples", self.num_samples, 1, 64)
        _check_int("execute_steps", self.execute_steps, 1, self.horizon)
        if self.temporal_ensemble is not None:
            _check_real("temporal_ensemble", self.temporal_ensemble, 0.0, 10.0, high_open=False)


def squared_cosine_alphas_cumprod(steps: int, s: float = 0.008) -> Tensor:
    """abar_t for t = 0..steps-1 (Nichol & Dhariwal's schedule, betas capped at 0.999)."""
    t = torch.arange(steps + 1, dtype=torch.float64) / steps
    f = torch.cos((t + s) / (1 + s) * math.pi / 2) ** 2
    betas = (1 - f[1:] / f[:-1]).clamp(max=0.999)
    return torch.cumprod(1 - betas, dim=0).float()  # (steps,)


def time_features(t: Tensor, steps: int) -> Tensor:
    """(B,) integer steps -> (B, TIME_FEATURES) sinusoidal embedding."""
    half = TIME_FEATURES // 2
    freqs = torch.exp(-math.log(1000.0) * torch.arange(half) / half)  # (half,)
    angles = (t.float() / steps * 1000.0)[:, None] * freqs  # (B, half)
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


class DiffusionPolicy(Standardized):
    """(current + ``history`` observations) -> sampled (``horizon``, act_dim) action chunks."""

    alphas_cumprod: Tensor  # (diffusion_steps,)

    def __init__(
        self,
        *,
        observation_dim: int,
        action_dim: int,
        horizon: int = 8,
        history: int = 1,
        hidden_dims: Sequence[int] = (256, 256, 256),
        diffusion_steps: int = 100,
        sampling_steps: int = 10,
        num_samples: int = 8,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__(observation_dim, action_dim)
        self.horizon, self.history = horizon, history
        self.diffusion_steps, self.sampling_steps = diffusion_steps, sampling_steps
        self.num_samples = num_samples
        self.register_buffer("alphas_cumprod", squared_cosine_alphas_cumprod(diffusion_steps))
        width = horizon * action_dim
        dims = [width + (history + 1) * observation_dim + TIME_FEATURES, *hidden_dims]
        layers: list[nn.Module] = []
        with torch.random.fork_rng(enabled=generator is not None):
            if generator is not None:  # nn init draws from the global RNG
                torch.manual_seed(int(torch.randint(2**62, (1,), generator=generator)))
            for fan_in, fan_out in itertools.pairwise(dims):
                layers += [nn.Linear(fan_in, fan_out), nn.SiLU()]
            layers.append(nn.Linear(dims[-1], width))
        self.denoiser = nn.Sequential(*layers)

    def noise_prediction(self, noisy: Tensor, t: Tensor, condition: Tensor) -> Tensor:
        """(B, C, A) noisy chunk, (B,) steps, (B, cond) flat standardised window -> (B, C, A) eps."""
        x = torch.cat([noisy.flatten(1), condition, time_features(t, self.diffusion_steps)], dim=1)
        return self.denoiser(x).view_as(noisy)

    def loss(
        self, window: Tensor, actions: Tensor, generator: torch.Generator | None = None
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """Standardised window (B, H+1, obs_dim) and padded chunk (B, C, A) -> DDPM noise MSE."""
        b = actions.shape[0]
        t = torch.randint(self.diffusion_steps, (b,), generator=generator)  # (B,)
        noise = torch.randn(actions.shape, generator=generator)  # (B, C, A)
        abar = self.alphas_cumprod[t][:, None, None]  # (B, 1, 1)
        noisy = abar.sqrt() * actions + (1 - abar).sqrt() * noise
        mse = (self.noise_prediction(noisy, t, window.flatten(1)) - noise).square().mean()
        return mse, {"noise_mse": mse.detach()}

    def sample(self, condition: Tensor, generator: torch.Generator | None) -> Tensor:
        """DDIM from (N, cond) flat standardised windows -> (N, C, A) standardised chunks."""
        n = condition.shape[0]
        x = torch.randn((n, self.horizon, self.action_dim), generator=generator)
        steps = torch.linspace(self.diffusion_steps - 1, 0, self.sampling_steps).round().long().tolist()
        for i, t in enumerate(steps):
            abar = self.alphas_cumprod[t]
            eps = self.noise_prediction(x, torch.full((n,), t), condition)
            x0 = ((x - (1 - abar).sqrt() * eps) / abar.sqrt()).clamp(-CLIP, CLIP)
            if i + 1 == len(steps):
                return x0
            abar_prev = self.alphas_cumprod[steps[i + 1]]
            eps = (x - abar.sqrt() * x0) / (1 - abar).sqrt()  # consistent with the clipped x0
            x = abar_prev.sqrt() * x0 + (1 - abar_prev).sqrt() * eps
        return x

    def predict(
        self, observations: Tensor, history: Tensor | None = None, generator: torch.Generator | None = None
    ) -> dict[str, Tensor]:
        """Raw (B, obs_dim) [+ (B, H, obs_dim)] -> ``action_chunks`` (B, C, A), ``actions`` (B, A)
        and ``std`` (B, A): the spread of the first action over ``num_samples`` chunks."""
        window = self.normalize_observations(observation_window(observations, history, self.history))
        b, s = window.shape[0], self.num_samples
        condition = window.flatten(1).repeat_interleave(s, dim=0)  # (B*S, cond), sample-major per row
        chunks = self.unstandardize_actions(self.sample(condition, generator)).view(b, s, self.horizon, -1)
        std = chunks[:, :, 0].std(dim=1, correction=0) if s > 1 else torch.zeros_like(chunks[:, 0, 0])
        return {"actions": chunks[:, 0, 0], "action_chunks": chunks[:, 0], "std": std}
