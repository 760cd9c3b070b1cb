"""``gmm``: an (ensemble) MLP whose head is a mixture of K diagonal Gaussians (robomimic's BC-GMM).

The head outputs, per member, K mixture logits, K means and K log-stds over the
standardised action. Training minimises the negative log-likelihood of the demonstrated
action, so two ways of acting in one state stay two modes instead of being averaged.

Serving pools an ensemble into one mixture of E*K components (weight pi/E each). The
action is the most likely component's mean, or, given a generator (a request's ``seed``),
a sample of the pooled mixture; rollouts track the mode per episode
(``learning.serving.actor.ModeTracker``). Uncertainty: the pooled mixture's std per action dimension
(``std``) and the component weights (``mode_weights``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import torch
from torch import Tensor

from learning.checks import bounded, check_bounds
from learning.models.base import Batch, FamilyConfig, PolicyModel
from learning.models.mlp import EnsembleMLP
from learning.models.normalizer import Normalizer

if TYPE_CHECKING:
    from learning.spec import PolicySpec, TrainingTerms

MAX_MODES = 32
LOG_STD_MIN, LOG_STD_MAX = -5.0, 0.0
"""Component log-stds (standardised units) are squashed into this range: no component is
wider than the demonstrations' own action spread (a wider one would explain hard samples
away, e.g. Pendulum's bang-bang swing-up, instead of fitting them)."""


@dataclass(frozen=True)
class GMMConfig(FamilyConfig):
    """Options of ``gmm``; the trunk takes the common hidden_dims, activation, dropout, ensemble_size.
    Trains 200 epochs on every episode (``TRAINING``) and keeps its mode through a rollout: for
    two ways of acting in one state (bimodal Reacher success 0.93, Pendulum-v1 0.997 normalised,
    mean of 3 training seeds, ``benchmarks/families_quality.py``); not for pauses (0.23)."""

    num_modes: int = bounded(3, 1, MAX_MODES)
    """Mixture components K per ensemble member. 3 rather than 5: on Pendulum-v1's swing-up
    (2000 steps, 20 episodes, training seeds 0/1/2) 5 modes scored 0.919/0.993/0.997
    normalised, 3 scored 0.996/0.997/0.991 (``benchmarks/families_quality.py``)."""
    nll_beta: float = bounded(1.0, 0.0, 1.0)
    """beta-NLL (Seitzer et al. 2022) per component: a component's log-likelihood term is
    weighted by its (detached) variance ** beta, so narrow components (actions that barely
    vary) do not drown the mean gradients of broad ones and hard samples are fitted rather
    than explained away by a wide component; 0 is the plain NLL."""

    TRAINING: ClassVar[dict[str, Any]] = {"epochs": 200, "val_split": 0.0}
    """200 epochs on every episode, the last weights kept. The mixture splits its modes late
    and in jumps, and no validation choice of epoch held on every set (training seeds 0/1/2,
    10 episodes):
    bimodal Reacher success 0.7 / 0.6 / 0.0 keeping the epoch of the best most-likely-mean
    error, 0.9 / 0.7 / 0.9 that of the closest mean of weight >= 0.1; Pendulum-v1 1.005 /
    1.006 / 0.994 and 1.005 / 0.736 / 0.948 normalised; the last of 200 epochs (no validation)
    0.9 / 1.0 / 0.9 and 1.006 / 1.005 / 1.004 (20 episodes: Pendulum 0.998 / 0.997 / 0.996;
    the last epoch with 2 of its 20 episodes held out: 0.645 / 0.661 / 0.990). Early stopping
    (patience 50) kept epoch 6 on Pendulum-v1's 2 validation episodes (-0.27)."""
    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        "conservative": {"num_modes": 2},
        "aggressive": {"num_modes": 8},
    }

    def __post_init__(self) -> None:
        check_bounds(self)


class GMMModel(PolicyModel):
    """Observation [+ goal] -> mixture of ``num_modes`` diagonal Gaussians over the action, per member."""

    exports_onnx = True

    def __init__(
        self,
        spec: PolicySpec,
        *,
        train: TrainingTerms | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__(spec, train=train, generator=generator)
        options = GMMConfig.from_dict(spec.options)
        self.num_modes, self.nll_beta = options.num_modes, options.nll_beta
        self.normalizer = Normalizer.of(spec)
        self.action_dim = self.normalizer.action_dim
        self.dropout = train.dropout if train is not None else 0.0
        self.mlp = EnsembleMLP(
            ensemble_size=spec.ensemble_size,
            input_dim=self.input_dim,
            output_dim=self.num_modes * (1 + 2 * self.action_dim),
            hidden_dims=spec.hidden_dims,
            activation=spec.activation,
            generator=generator,
        )

    def mixture(self, x: Tensor, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """(E, B, in) or (B, in) inputs -> log-weights (E, B, K), means and log-stds (E, B, K, A),
        in standardised action units. ``generator`` draws dropout masks (training only)."""
        masks = None
        if self.dropout and generator is not None:
            e, b, p = self.mlp.ensemble_size, x.shape[-2], self.dropout
            masks = [
                torch.empty(e, b, h, device=x.device).bernoulli_(1 - p, generator=generator).div_(1 - p)
                for h in self.spec.hidden_dims
            ]
        out = self.mlp(x, dropout_masks=masks)  # (E, B, K * (1 + 2A))
        e, b = out.shape[:2]
        k, a = self.num_modes, self.action_dim
        logits = out[..., :k]  # (E, B, K)
        means = out[..., k : k + k * a].reshape(e, b, k, a)
        raw = out[..., k + k * a :].reshape(e, b, k, a)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(raw) + 1)
        return torch.log_softmax(logits, dim=-1), means, log_std

    def loss(self, batch: Batch) -> tuple[Tensor, dict[str, Tensor]]:
        """(beta-weighted) NLL of standardised actions (E, B, A) given inputs (E, B, in),
        summed over members; ``"loss"`` is the plain NLL. Validation also reports ``"selection"``,
        the served action's (most likely component's mean) squared error: the NLL rewards
        ever narrower components and bottomed out at epoch 17 of 140 on Pendulum-v1, whose
        weights never swing up (normalised 0.23-0.93 over seeds 0-2). On bimodal demonstrations
        it keeps epochs that average the modes (it scores the other mode's right answer as an
        error), so by default the last weights are kept (``GMMConfig.TRAINING``)."""
        generator = batch.generator if batch.training else None
        log_w, means, log_std = self.mixture(batch.observations, generator)
        z = (batch.actions[:, :, None, :] - means) * torch.exp(-log_std)  # (E, B, K, A)
        log_normal = -0.5 * z.square() - log_std - 0.5 * math.log(2 * math.pi)
        log_joint = log_w + log_normal.sum(dim=-1)  # (E, B, K)
        log_p = torch.logsumexp(log_joint, dim=-1)  # (E, B)
        nll = -log_p.mean(dim=1)  # (E,)
        if not batch.training:  # the kept weights are those whose served action is closest
            e, b, _, a = means.shape
            chosen = means.gather(2, log_w.argmax(dim=-1)[..., None, None].expand(e, b, 1, a))[:, :, 0]
            selection = (chosen - batch.actions).square().mean()
            return nll.sum(), {"loss": nll.detach().mean(), "selection": selection.detach()}
        if not self.nll_beta:
            return nll.sum(), {"loss": nll.detach().mean()}
        # beta-NLL per component and dimension, in EM form: d(log p)/d(mean_k, log_std_k) is
        # r_k * d(log N_k), so the means and stds learn from sum_k sg(r_k var_k^beta) log N_k,
        # the mixture weights from the plain likelihood with the components held fixed.
        responsibility = torch.softmax(log_joint, dim=-1).detach()  # (E, B, K)
        scale = torch.exp(2 * self.nll_beta * log_std).detach()  # (E, B, K, A)
        components = -(responsibility[..., None] * scale * log_normal).sum(dim=(-2, -1))  # (E, B)
        weights = -torch.logsumexp(log_w + log_normal.sum(dim=-1).detach(), dim=-1)  # (E, B)
        return (components + weights).mean(dim=1).sum(), {"loss": nll.detach().mean()}

    def components(
        self, observations: Tensor, goals: Tensor | None = None, images: dict[str, Tensor] | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Raw inputs -> the ensemble-pooled mixture: weights (B, E*K), means and stds (B, E*K, A)
        in standardised action units (``normalizer.to_env`` maps a mean to env units)."""
        log_w, means, log_std = self.mixture(self.inputs(observations, goals, images))
        e, b, k, a = means.shape
        weights = (log_w.exp() / e).permute(1, 0, 2).reshape(b, e * k)  # (B, E*K) pooled
        means = means.permute(1, 0, 2, 3).reshape(b, e * k, a)  # (B, E*K, A)
        stds = log_std.exp().permute(1, 0, 2, 3).reshape(b, e * k, a)
        return weights, means, stds

    def serve(
        self,
        observations: Tensor,
        goals: Tensor | None = None,
        history: Tensor | None = None,
        generator: torch.Generator | None = None,
        images: dict[str, Tensor] | None = None,
        image_history: dict[str, Tensor] | None = None,
    ) -> dict[str, Tensor]:
        """Raw (B, obs_dim) [+ (B, goal_dim)] -> ``actions`` (B, A), ``std`` (B, A),
        ``mode_weights`` (B, E*K). No generator: the most likely component's mean; else a sample."""
        weights, means, stds = self.components(observations, goals, images)
        b, a = means.shape[0], means.shape[2]
        if generator is None:
            chosen = _component(means, weights.argmax(dim=-1))  # (B, A)
        else:
            pick = torch.multinomial(weights, 1, generator=generator)[:, 0]  # (B,)
            noise = torch.randn(b, a, generator=generator, device=means.device)
            chosen = _component(means, pick) + _component(stds, pick) * noise
        mean = (weights[..., None] * means).sum(dim=1)  # (B, A) mixture mean
        second = (weights[..., None] * (stds.square() + means.square())).sum(dim=1)
        spread = (second - mean.square()).clamp_min(0).sqrt() * self.normalizer.action_std  # (B, A)
        return {"actions": self.normalizer.to_env(chosen), "std": spread, "mode_weights": weights}


def _component(values: Tensor, index: Tensor) -> Tensor:
    """(B, N, A) per-component values, (B,) component ids -> (B, A) (gather: ONNX-traceable)."""
    return values.gather(1, index[:, None, None].expand(-1, 1, values.shape[-1]))[:, 0]
