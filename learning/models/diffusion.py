"""``diffusion``: a denoiser over an action chunk, conditioned on recent observations
(Diffusion Policy, Chi et al. 2023, with an MLP denoiser for low-dimensional states).

Training is DDPM's: a chunk of ``horizon`` standardised actions x0 is noised to
x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps for a random t of ``diffusion_steps``
(squared-cosine schedule) and the MLP learns to recover the clean chunk x0 from
(x_t, t, observations) (Diffusion Policy's ``prediction_type="sample"``: predicting eps
instead makes x0 = (x_t - sqrt(1 - abar) eps) / sqrt(abar) blow up at the noisiest steps,
where abar is ~0, which few-step DDIM sampling cannot afford). Chunks that
run past an episode's end repeat its last action, as Diffusion Policy pads them.

Predict is DDIM (eta = 0) over ``sampling_steps`` evenly spaced steps, from noise drawn
with the caller's generator (a request's ``seed``): the same seed gives the same chunk.
``num_samples`` chunks are drawn in one batched pass; the first is the answer and the
spread of their first actions is the uncertainty (``std``). No ONNX export: the sampling
loop and its noise are not one traced graph; the artifact is safetensors only.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

import torch
from torch import Tensor, nn

from learning.checks import bounded, check_bounds, check_int, fail
from learning.models.base import Batch, FamilyConfig, PolicyModel
from learning.models.normalizer import Normalizer
from learning.models.windows import window_batch
from learning.runtime import device_generator

if TYPE_CHECKING:
    from learning.spec import PolicySpec, TrainingTerms

MAX_HORIZON = 64
MAX_HISTORY = 32
TIME_FEATURES = 32
"""Sinusoidal features of the diffusion step fed to the denoiser."""
SELECTION_ROWS = 256
"""Validation rows (evenly strided) whose sampled first actions score the epoch."""
CLIP = 5.0
"""Without action bounds, predicted clean chunks are clipped to +-CLIP standardised units at
every DDIM step; with them, to the action box (Diffusion Policy clips to its [-1, 1]-scaled
action range). A fixed +-5 std cut off InvertedPendulum-v5's corrective first actions,
25-36 std out since the expert barely acts once the pole is upright."""


@dataclass(frozen=True)
class DiffusionConfig(FamilyConfig):
    """Options of ``diffusion``; the denoiser MLP takes the common hidden_dims. Trains 300 epochs
    and keeps the last weights (``TRAINING``): for pauses and several ways of acting (pausing
    Reacher success 0.83, bimodal 0.78, 0.88 executing 4 per chunk; Pendulum-v1 0.999,
    InvertedPendulum-v5 0.946 normalised; mean of 3 training seeds); the slowest to train and
    predict (DDIM, 10 steps, 4 samples)."""

    horizon: int = bounded(8, 1, MAX_HORIZON)
    """Actions per denoised chunk."""
    history: int = bounded(1, 0, MAX_HISTORY)
    """Past observations the denoiser is conditioned on, next to the current one."""
    diffusion_steps: int = bounded(100, 2, 1000)
    """DDPM noise levels in training."""
    sampling_steps: int = bounded(10, 1, 1000)
    """DDIM steps at predict time (at most diffusion_steps)."""
    num_samples: int = bounded(4, 1, 64)
    """Chunks drawn per observation at predict time; their spread is the uncertainty."""
    execute_steps: int = field(default=1, metadata={"ge": 1})  # at most horizon: checked below
    """Default receding horizon of evaluations: actions of a chunk executed before re-planning.
    1 re-plans every step (Pendulum-v1: 0.999 normalised, 0.857 executing 4 open-loop;
    InvertedPendulum-v5 0.946 against 0.808); executing 4 does better where demonstrations act
    several ways or pause (bimodal / pausing Reacher success 0.88 / 0.88 against 0.78 / 0.83;
    mean of 3 training seeds), and an evaluation may choose it. Not chosen from the data as
    act's is: the statistic act chooses by (``learning.train.execution``), measured on the
    sampled first action, was 0.30 / 0.63 / 0.60 on Pendulum-v1 by training seed against
    0.56 / 0.64 / 0.39 on bimodal Reacher, so it does not tell them apart for diffusion."""
    temporal_ensemble: float | None = bounded(None, 0.0, 10.0)
    """Default ACT-style temporal-ensembling weight of evaluations; null uses execute_steps."""

    TRAINING: ClassVar[dict[str, Any]] = {"epochs": 300, "keep_best": False}
    """300 epochs, the last weights kept. A moving average of the weights (ema_decay 0.999,
    as Diffusion Policy keeps) helped the larger sets (training seeds 0/1/2, 20 episodes:
    bimodal Reacher success 0.78 -> 0.92, pausing 0.83 -> 0.95, InvertedPendulum-v5 0.946 ->
    0.971 normalised) but lagged on the small ones (Pendulum-v1 0.999 -> 0.878, seed 0 0.845
    with a warm-up; Reacher-v5 0.997 -> 0.975), so it is not the default. Denoising needs
    many more passes than regression:
    bimodal Reacher success 0.45 with the standard 100 epochs (3500 steps), 0.9 with 286
    (10000 steps, kept epoch 266, training seed 0). In epochs, so a small set trains fewer
    steps (a fixed 10000 steps took 103 s on Pendulum-v1's 20 demonstrations, 714 epochs).
    The sampled selection is noisy on small validation sets: Pendulum-v1 training seed 1 kept
    epoch 91 of 300 (0.54 normalised; the last epoch 0.99), and early stopping with patience
    100 ended InvertedPendulum-v5 seed 1 at 0.22 (the last of 300 epochs: 1.00)."""
    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        "conservative": {"sampling_steps": 5, "num_samples": 2},
        "aggressive": {"horizon": 16, "sampling_steps": 16, "num_samples": 8},
    }

    def __post_init__(self) -> None:
        check_bounds(self)
        if self.sampling_steps > self.diffusion_steps:
            fail("sampling_steps", f"at most diffusion_steps ({self.diffusion_steps})", self.sampling_steps)
        check_int("execute_steps", self.execute_steps, 1, self.horizon)


def squared_cosine_alphas_cumprod(steps: int, s: float = 0.008) -> Tensor:
    """abar_t for t = 0..steps-1 (Nichol & Dhariwal's schedule, betas capped at 0.999)."""
    t = torch.arange(steps + 1, dtype=torch.float64) / steps
    f = torch.cos((t + s) / (1 + s) * math.pi / 2) ** 2
    betas = (1 - f[1:] / f[:-1]).clamp(max=0.999)
    return torch.cumprod(1 - betas, dim=0).float()  # (steps,)


def time_features(t: Tensor, steps: int) -> Tensor:
    """(B,) integer steps -> (B, TIME_FEATURES) sinusoidal embedding."""
    half = TIME_FEATURES // 2
    freqs = torch.exp(-math.log(1000.0) * torch.arange(half, device=t.device) / half)  # (half,)
    angles = (t.float() / steps * 1000.0)[:, None] * freqs  # (B, half)
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


class DiffusionModel(PolicyModel):
    """(current + ``history`` observations) -> sampled (``horizon``, act_dim) action chunks."""

    alphas_cumprod: Tensor  # (diffusion_steps,)
    stochastic = True  # DDIM starts from noise

    def __init__(
        self,
        spec: PolicySpec,
        *,
        train: TrainingTerms | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__(spec, train=train, generator=generator)
        o = DiffusionConfig.from_dict(spec.options)
        self.chunk_size, self.history = o.horizon, o.history
        self.diffusion_steps, self.sampling_steps, self.num_samples = (
            o.diffusion_steps,
            o.sampling_steps,
            o.num_samples,
        )
        self.normalizer = Normalizer.of(spec)
        self.action_dim = self.normalizer.action_dim
        low, high = spec.action.low, spec.action.high
        bounded = low is not None and high is not None and all(map(math.isfinite, [*low, *high]))
        self.box = (torch.tensor(low), torch.tensor(high)) if bounded else None
        """The action box (act_dim,) x 2 in env units, or None."""
        self.register_buffer("alphas_cumprod", squared_cosine_alphas_cumprod(o.diffusion_steps))
        width = o.horizon * self.action_dim
        dims = [width + (o.history + 1) * self.input_dim + TIME_FEATURES, *spec.hidden_dims]
        layers: list[nn.Module] = []
        with torch.random.fork_rng():
            if generator is not None:  # nn's initialisers draw from the global RNG
                torch.manual_seed(int(torch.randint(2**62, (1,), generator=generator)))
            for fan_in, fan_out in itertools.pairwise(dims):
                layers += [nn.Linear(fan_in, fan_out), nn.SiLU()]
            layers.append(nn.Linear(dims[-1], width))
        self.denoiser = nn.Sequential(*layers)

    def denoise(self, noisy: Tensor, t: Tensor, condition: Tensor) -> Tensor:
        """(B, C, A) noisy chunk, (B,) steps, (B, cond) flat normalised window -> (B, C, A) clean chunk."""
        x = torch.cat([noisy.flatten(1), condition, time_features(t, self.diffusion_steps)], dim=1)
        return self.denoiser(x).view_as(noisy)

    def loss(self, batch: Batch) -> tuple[Tensor, dict[str, Tensor]]:
        """DDPM denoising MSE on the padded standardised chunk (1, B, C, A) given (1, B, H+1, in).

        Validation batches draw their steps and noise from a fixed seed (the loss compares
        across epochs) and also report ``"selection"``: over ``num_samples`` DDIM-sampled
        chunks, the squared error of the first action closest to the demonstrated one (what
        rollouts execute; the denoising loss at random noise levels is a poor guide to which
        epoch samples best). The closest of several, not one sample's error: one sample from
        the demonstrator's other mode is a right answer, and scoring it as an error kept the
        epochs that average the modes (bimodal Reacher, training seed 2: epoch 26 of 143,
        success 0.35). The selection samples every k-th row, at most ``SELECTION_ROWS``: DDIM on
        all 1000 bimodal validation rows was 60 % of an epoch's time.
        """
        window, actions, _ = window_batch(batch)  # padded chunks: every step is learnt
        b, device = actions.shape[0], actions.device
        g = batch.generator if batch.training else device_generator(device, 0)
        t = torch.randint(self.diffusion_steps, (b,), generator=g, device=device)  # (B,)
        noise = torch.randn(actions.shape, generator=g, device=device)  # (B, C, A)
        abar = self.alphas_cumprod[t][:, None, None]  # (B, 1, 1)
        noisy = abar.sqrt() * actions + (1 - abar).sqrt() * noise
        mse = (self.denoise(noisy, t, window.flatten(1)) - actions).square().mean()
        if batch.training:
            return mse, {"loss": mse.detach()}
        n, every = self.num_samples, -(-b // SELECTION_ROWS)  # DDIM on at most SELECTION_ROWS rows
        window, actions = window[::every], actions[::every]
        sampled = self.sample(window.flatten(1).repeat_interleave(n, dim=0), g)  # (B'*S, C, A)
        first = sampled[:, 0].view(window.shape[0], n, -1)  # (B', S, A)
        closest = (first - actions[:, None, 0]).square().mean(dim=2).amin(dim=1)  # (B',)
        return mse, {"loss": mse, "selection": closest.mean()}

    def sample(self, condition: Tensor, generator: torch.Generator | None) -> Tensor:
        """DDIM from (N, cond) flat normalised windows -> (N, C, A) standardised chunks."""
        n, device = condition.shape[0], condition.device
        if self.box is None:
            low = torch.full((self.action_dim,), -CLIP, device=device)
            high = torch.full((self.action_dim,), CLIP, device=device)
        else:
            low, high = (self.normalizer.standardize_actions(b.to(device, condition.dtype)) for b in self.box)
        x = torch.randn((n, self.chunk_size, self.action_dim), generator=generator, device=device)
        steps = torch.linspace(self.diffusion_steps - 1, 0, self.sampling_steps).round().long().tolist()
        for i, t in enumerate(steps):
            abar = self.alphas_cumprod[t]
            x0 = self.denoise(x, torch.full((n,), t, device=device), condition).clamp(low, high)
            if i + 1 == len(steps):
                return x0
            abar_prev = self.alphas_cumprod[steps[i + 1]]
            eps = (x - abar.sqrt() * x0) / (1 - abar).sqrt()  # the noise this x0 implies
            x = abar_prev.sqrt() * x0 + (1 - abar_prev).sqrt() * eps
        return x

    def served_chunks(self, window: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """(B, H+1, in) normalised windows -> (B, C, A) standardised chunks, one DDIM sample each
        (as ``serve`` answers with its first sample)."""
        return self.sample(window.flatten(1), generator)

    def serve(
        self,
        observations: Tensor,
        goals: Tensor | None = None,
        history: Tensor | None = None,
        generator: torch.Generator | None = None,
        images: dict[str, Tensor] | None = None,
        image_history: dict[str, Tensor] | None = None,
    ) -> dict[str, Tensor]:
        """Raw (B, obs_dim) [+ goals, (B, H, obs_dim) history] -> ``action_chunks`` (B, C, A),
        ``actions`` (B, A) and ``std`` (B, A), the spread of the first action over ``num_samples``."""
        window = self.window_inputs(observations, goals, history, images, image_history)
        b, s = window.shape[0], self.num_samples
        condition = window.flatten(1).repeat_interleave(s, dim=0)  # (B*S, cond), a row's samples together
        chunks = self.normalizer.to_env(self.sample(condition, generator)).view(b, s, self.chunk_size, -1)
        first = chunks[:, :, 0]  # (B, S, A)
        std = first.std(dim=1, correction=0) if s > 1 else torch.zeros_like(first[:, 0])
        return {"actions": first[:, 0], "action_chunks": chunks[:, 0], "std": std}
