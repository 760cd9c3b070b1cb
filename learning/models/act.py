"""``act``: a small transformer that predicts a chunk of future actions (ACT, Zhao et al. 2023).

Tokens: the current observation and ``history`` past ones (each encoded to ``d_model`` by
an MLP of the common ``hidden_dims``, as ACT encodes its proprioception, plus a learnt
position embedding), an optional CVAE latent token, and ``chunk_size``
learnt action queries; one transformer encoder runs over all of them and the query
outputs are read out as the chunk (DETR-style, without a separate decoder stack, which
keeps predict in a few milliseconds on a CPU). With ``direct_head`` (the default) a linear
read-out of the current observation's encoder features is added to the chunk, so the
precise state feedback of the first actions does not have to pass the transformer.
Loss: MSE (``loss``: or ACT's L1) on the standardised chunk, masked where the chunk runs
past the episode's end.

With ``cvae`` a small MLP encodes (observations, demonstrated chunk) into a Gaussian
latent during training (KL to N(0, I) weighted by ``kl_weight``, as in ACT); at predict
time the latent is the prior's mean, 0.

With ``num_modes`` > 1 (the default 2) the read-out predicts that many chunk hypotheses
and their probabilities (from the current observation's features), trained winner-takes-all:
the hypothesis closest to the demonstrated chunk learns it, the probabilities learn which
one was closest. Predict answers the most likely hypothesis's chunk.

Uncertainty: an ``act`` policy is one deterministic member (``ensemble_size`` is refused for
it); its ``std`` is the probability-weighted spread of the hypotheses' first actions (zeros
with one hypothesis, as a single-member ``mlp``'s). Use ``gmm`` or an ``mlp`` ensemble where a
calibrated spread is needed, ``diffusion`` for sample spread.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar, Literal

import torch
from torch import Tensor, nn

from learning.checks import bounded, check_bool, check_bounds, check_choice, check_int, fail
from learning.models.base import Batch, FamilyConfig, PolicyModel
from learning.models.normalizer import Normalizer
from learning.models.windows import window_batch

if TYPE_CHECKING:
    from learning.spec import PolicySpec, TrainingTerms

MAX_CHUNK = 100
_ACTIVATIONS: dict[str, type[nn.Module]] = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU}
MAX_HISTORY = 32
MAX_MODES = 8
SELECTION_FLOOR = 0.1
"""Validation scores a row by its closest chunk hypothesis of at least this probability (the
most likely one always is), as ``gmm`` scores its components."""


@dataclass(frozen=True)
class ACTConfig(FamilyConfig):
    """Options of ``act``; the observation encoder takes the common hidden_dims and activation.
    The default sizes train the standard 100 epochs in 5-22 s on the benchmark sets (2 shared
    CPU cores) and predict in a few milliseconds; presets change the common options only.
    For pauses and several ways of acting, with the execution training chooses from the data
    (see execute_steps): pausing Reacher success 0.92, bimodal 0.93 (0.80 / 0.78 re-planning
    every step); InvertedPendulum-v5 1.00 normalised, Pendulum-v1 0.82-1.00 by training seed
    (both re-plan every step); mean of 3 training seeds, ``benchmarks/families_quality.py``."""

    chunk_size: int = bounded(10, 1, MAX_CHUNK)
    """Future actions predicted per observation."""
    history: int = bounded(0, 0, MAX_HISTORY)
    """Past observations the transformer sees next to the current one."""
    d_model: int = bounded(32, 8, 1024)
    """Token width."""
    num_layers: int = bounded(1, 1, 12)
    """Transformer encoder layers."""
    num_heads: int = bounded(2, 1, 64)
    """Attention heads (must divide d_model)."""
    feedforward_dim: int = bounded(64, 8, 8192)
    """Hidden width of each layer's feed-forward block."""
    cvae: bool = False
    """Condition on a CVAE latent (ACT's style variable, 0 at predict time)."""
    latent_dim: int = bounded(16, 1, 256)
    """Size of the CVAE latent."""
    kl_weight: float = bounded(10.0, 0.0)
    """Weight of the KL term with cvae."""
    loss: Literal["mse", "l1"] = "mse"
    """Chunk loss on standardised actions: mse | l1 (ACT's). L1 fits the conditional median
    with sign-only gradients: on scripted experts (saturated, bang-bang torques, most actions
    near 0) it underfits the rare large actions and Pendulum-v1 never swings up (again with
    direct_head: -0.12 normalised, success 0.0, 20 episodes, 1500 steps; mse 0.96)."""
    direct_head: bool = True
    """Add a linear read-out of the current observation's encoder features to the chunk (a
    skip past the transformer; versions stored before this option have none). Without it the
    executed first action passes the attention and the final LayerNorm only, and on
    InvertedPendulum-v5's narrow LQR feedback training seeds 1 / 2 scored 0.40 / 0.72
    normalised (1500 steps, 20 episodes), Pendulum-v1 0.79; with it 1.00 / 1.00 and 0.96.
    (Weighting the loss towards the first chunk steps instead: 0.74 and 0.77.)"""
    num_modes: int = bounded(2, 1, MAX_MODES)
    """Chunk hypotheses: the head predicts num_modes chunks and their probabilities, trained
    winner-takes-all (the closest chunk learns it, the probabilities learn which was closest)
    and served as the most likely one, so demonstrations that act two ways in one state keep
    two chunks instead of their average; 1 is ACT's single chunk (versions stored before this
    option). Training seed 0, 10 episodes: bimodal Reacher success 0.5 / 0.7 re-planning every
    step / every 2 (one chunk: 0.4 / 0.5), Pendulum-v1 1.006 normalised (one chunk: 0.959)."""
    execute_steps: int | None = field(default=None, metadata={"ge": 1})  # at most chunk_size
    """Default receding horizon of evaluations: actions of a chunk executed before re-planning.
    null (the default, with temporal_ensemble null): chosen from the data at the end of training
    and stored in the version's spec (``learning.train.execution``): ACT's temporal ensembling
    0.01 where the served first action's validation error is at least 0.3 of the demonstrated
    actions' variance (demonstrations that act several ways or pause: bimodal / pausing Reacher
    0.39-0.80 over training seeds 0-2), else 1, re-planning every step (precise state feedback:
    Pendulum-v1 0.10-0.21, InvertedPendulum-v5 0.0001-0.08, Reacher-v5 0.04-0.09). Temporal
    ensembling 0.01 on every set: bimodal / pausing Reacher success 0.93 / 0.92 against
    0.78 / 0.80 re-planning every step, but Pendulum-v1 0.57 and InvertedPendulum-v5 0.08
    normalised against 0.94 / 1.00 (mean of 3 training seeds). Camera datasets re-plan every
    step (not measured there). A number sets it (and no choice is made)."""
    temporal_ensemble: float | None = bounded(None, 0.0, 10.0)
    """Default ACT temporal-ensembling weight of evaluations; null uses execute_steps. ACT's
    0.01 averages chunks predicted up to chunk_size steps ago: it helps where demonstrations
    pause or act several ways but lags behind a fast feedback task; with execute_steps null
    too, training chooses (see execute_steps). A number sets it (and no choice is made)."""

    TRAINING: ClassVar[dict[str, Any]] = {"keep_best": False, "ema_decay": 0.99}
    """The standard 100 epochs, the moving average of the weights (decay 0.99) kept: the
    first-action selection kept weakly swinging epochs on Pendulum-v1 (training seeds 1/2,
    20 episodes: 0.688 / 0.921 normalised, the average of the last weights 0.820 / 0.998)."""
    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        "conservative": {"d_model": 16, "feedforward_dim": 32},
        "aggressive": {"d_model": 64, "num_layers": 2, "num_heads": 4, "feedforward_dim": 128},
    }
    STORED_DEFAULTS: ClassVar[dict[str, Any]] = {"direct_head": False, "num_modes": 1}
    SMOOTHED_EXECUTION: ClassVar[dict[str, Any] | None] = {"temporal_ensemble": 0.01}

    def __post_init__(self) -> None:
        check_bounds(self)
        if self.d_model % self.num_heads:
            fail("num_heads", f"a divisor of d_model {self.d_model}", self.num_heads)
        check_bool("cvae", self.cvae)
        check_choice("loss", self.loss, ("mse", "l1"))
        check_bool("direct_head", self.direct_head)
        if self.execute_steps is not None:
            check_int("execute_steps", self.execute_steps, 1, self.chunk_size)


class ACTModel(PolicyModel):
    """(current + ``history`` observations) -> (``chunk_size``, act_dim) actions."""

    exports_onnx = True

    def __init__(
        self,
        spec: PolicySpec,
        *,
        train: TrainingTerms | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__(spec, train=train, generator=generator)
        o = ACTConfig.from_stored(spec.options)
        self.chunk_size, self.history, self.cvae = o.chunk_size, o.history, o.cvae
        self.latent_dim, self.kl_weight, self.loss_type = o.latent_dim, o.kl_weight, o.loss
        self.num_modes = o.num_modes
        self.normalizer = Normalizer.of(spec)
        width, act_dim = self.input_dim, self.normalizer.action_dim
        dropout = train.dropout if train is not None else 0.0
        with torch.random.fork_rng():
            if generator is not None:  # nn's initialisers draw from the global RNG
                torch.manual_seed(int(torch.randint(2**62, (1,), generator=generator)))
            dims = [width, *spec.hidden_dims]
            encoder: list[nn.Module] = []
            for fan_in, fan_out in itertools.pairwise(dims):
                encoder += [nn.Linear(fan_in, fan_out), _ACTIVATIONS[spec.activation]()]
            self.observation_in = nn.Sequential(*encoder, nn.Linear(dims[-1], o.d_model))
            self.positions = nn.Parameter(0.02 * torch.randn(o.history + 1 + int(o.cvae), o.d_model))
            self.queries = nn.Parameter(0.02 * torch.randn(o.chunk_size, o.d_model))
            layer = nn.TransformerEncoderLayer(
                o.d_model, o.num_heads, o.feedforward_dim, dropout, batch_first=True, norm_first=True
            )
            self.encoder = nn.TransformerEncoder(layer, o.num_layers, enable_nested_tensor=False)
            self.norm = nn.LayerNorm(o.d_model)
            k = o.num_modes
            self.action_out = nn.Linear(o.d_model, k * act_dim)
            self.direct = nn.Linear(dims[-1], k * o.chunk_size * act_dim) if o.direct_head else None
            if o.cvae:
                self.latent_in = nn.Linear(o.latent_dim, o.d_model)
                self.posterior = nn.Sequential(
                    nn.Linear((o.history + 1) * width + o.chunk_size * act_dim, 256),
                    nn.ReLU(),
                    nn.Linear(256, 2 * o.latent_dim),
                )
            self.mode_logits = nn.Linear(dims[-1], k) if k > 1 else None
    def decode(self, window: Tensor, latent: Tensor | None) -> Tensor:
        """(B, H+1, in) normalised window [+ (B, latent_dim)] -> (B, C, A) standardised chunk
        (the most likely hypothesis's with num_modes > 1)."""
        chunks, logits = self.hypotheses(window, latent)
        if logits is None:
            return chunks[:, 0]
        return _pick(chunks, logits.argmax(dim=-1))

    def hypotheses(self, window: Tensor, latent: Tensor | None) -> tuple[Tensor, Tensor | None]:
        """(B, H+1, in) normalised window [+ latent] -> (B, K, C, A) standardised chunks and
        (B, K) log-probabilities (None for one hypothesis)."""
        features = self.observation_in[:-1](window)  # (B, H+1, hidden)
        tokens = self.observation_in[-1](features)  # (B, H+1, d)
        if latent is not None:
            tokens = torch.cat([self.latent_in(latent)[:, None, :], tokens], dim=1)  # (B, 1+H+1, d)
        tokens = tokens + self.positions
        queries = self.queries.expand(window.shape[0], -1, -1)  # (B, C, d)
        out = self.encoder(torch.cat([tokens, queries], dim=1))  # (B, T + C, d)
        b, k, c = window.shape[0], self.num_modes, self.chunk_size
        chunks = self.action_out(self.norm(out[:, -c:])).view(b, c, k, -1).transpose(1, 2)  # (B, K, C, A)
        if self.direct is not None:  # from the current observation's features
            chunks = chunks + self.direct(features[:, -1]).view(b, k, c, -1)
        if self.mode_logits is None:
            return chunks, None
        return chunks, torch.log_softmax(self.mode_logits(features[:, -1]), dim=-1)

    def loss(self, batch: Batch) -> tuple[Tensor, dict[str, Tensor]]:
        """MSE (or L1) on the standardised chunk of the closest hypothesis, masked past the
        episode's end [+ the probabilities' cross-entropy of that hypothesis, reported as
        ``"mode_choice"``] [+ kl_weight * KL]. Validation also reports ``"selection"``, the first
        action's error (``_selection``): the chunk's later steps are predicted open-loop and
        overfit long before the executed first one does."""
        window, actions, mask = window_batch(batch)  # (B, H+1, in), (B, C, A), (B, C)
        weights = mask[..., None].to(actions.dtype)  # (B, C, 1)
        latent = kl = None
        if self.cvae:
            stats = self.posterior(torch.cat([window.flatten(1), (actions * weights).flatten(1)], dim=1))
            mu, log_var = stats.chunk(2, dim=-1)  # (B, latent_dim) each
            noise: Tensor | float = 0.0
            if batch.training:
                noise = torch.randn(mu.shape, generator=batch.generator, device=mu.device)
            latent = mu + torch.exp(0.5 * log_var) * noise
            kl = (-0.5 * (1 + log_var - mu.square() - log_var.exp()).sum(dim=-1)).mean()
        chunks, log_p = self.hypotheses(window, latent)  # (B, K, C, A), (B, K) | None
        diff = chunks - actions[:, None]
        err = diff.abs() if self.loss_type == "l1" else diff.square()  # (B, K, C, A)
        per_row = (err * weights[:, None]).sum(dim=(2, 3))  # (B, K)
        norm = (weights.sum() * actions.shape[-1]).clamp_min(1.0)
        winner = per_row.argmin(dim=1)  # (B,): the hypothesis that learns the row
        fit = per_row.gather(1, winner[:, None]).sum() / norm
        total = fit
        metrics = {"loss": fit.detach()}
        if log_p is not None:  # the probabilities learn which hypothesis was closest
            choice = -log_p.gather(1, winner[:, None]).mean()
            total = total + choice
            metrics["mode_choice"] = choice.detach()
        if not batch.training:  # the kept weights are those that best predict the next action
            metrics["selection"] = self._selection(window, actions, chunks, log_p, latent is not None)
        if kl is None:
            return total, metrics
        return total + self.kl_weight * kl, metrics | {"kl": kl.detach()}

    def _selection(
        self, window: Tensor, actions: Tensor, chunks: Tensor, log_p: Tensor | None, posterior: bool
    ) -> Tensor:
        """Validation first-action error (the loss's kind) as served: with the prior's mean latent (the
        posterior has seen the demonstrated chunk), and of the closest hypothesis of probability
        >= SELECTION_FLOOR (a right answer in the demonstrator's other mode is no error)."""
        if posterior:
            prior = torch.zeros(window.shape[0], self.latent_dim, device=window.device)
            chunks, log_p = self.hypotheses(window, prior)
        diff = chunks[:, :, 0] - actions[:, None, 0]
        err = (diff.abs() if self.loss_type == "l1" else diff.square()).mean(dim=-1)  # (B, K)
        if log_p is not None:
            servable = (log_p >= math.log(SELECTION_FLOOR)) | (log_p == log_p.amax(dim=-1, keepdim=True))
            err = err.masked_fill(~servable, math.inf)
        return err.amin(dim=1).mean().detach()

    def served_chunks(self, window: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """(B, H+1, in) normalised windows -> (B, C, A) standardised chunks as ``serve`` answers
        them (the prior's mean latent, the most likely hypothesis); ``generator`` is unused."""
        latent = torch.zeros(window.shape[0], self.latent_dim, device=window.device) if self.cvae else None
        return self.decode(window, latent)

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
        ``actions`` (B, A), the chunk's first (the most likely hypothesis's), and ``std`` (B, A):
        the hypotheses' spread of first actions (zeros with one)."""
        window = self.window_inputs(observations, goals, history, images, image_history)
        latent = torch.zeros(window.shape[0], self.latent_dim, device=window.device) if self.cvae else None
        chunks, log_p = self.hypotheses(window, latent)
        if log_p is None:
            chunk = self.normalizer.to_env(chunks[:, 0])  # (B, C, A)
            return {"actions": chunk[:, 0], "action_chunks": chunk, "std": torch.zeros_like(chunk[:, 0])}
        chunk = self.normalizer.to_env(_pick(chunks, log_p.argmax(dim=-1)))
        firsts = self.normalizer.to_env(chunks[:, :, 0])  # (B, K, A)
        p = log_p.exp()[..., None]  # (B, K, 1)
        mean = (p * firsts).sum(dim=1)
        std = (p * (firsts - mean[:, None]).square()).sum(dim=1).sqrt()  # (B, A) spread of the hypotheses
        return {"actions": chunk[:, 0], "action_chunks": chunk, "std": std}


def _pick(chunks: Tensor, index: Tensor) -> Tensor:
    """(B, K, C, A) hypotheses, (B,) ids -> (B, C, A) (gather: ONNX-traceable)."""
    return chunks.gather(1, index[:, None, None, None].expand(-1, 1, *chunks.shape[2:]))[:, 0]
