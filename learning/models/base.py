"""The policy-family plugin interface: what a family provides, and what the engine hands it.

A family is a pair registered by its ``policy_type`` in :mod:`learning.models.registry`
(as lerobot pairs ``configuration_X`` with ``modeling_X``):

**Config** - a frozen dataclass subclassing :class:`FamilyConfig`, one field per family
option with a default and a docstring, and ``PRESETS``, its sizes per training preset.
``__post_init__`` validates with
:mod:`learning.checks` (``ValueError("<field>: must be <allowed>, got <value>")``);
``from_dict`` refuses unknown keys and names the allowed ones. The options sit in the
training config next to the common ones (``TrainConfig.options``) and in the artifact
(``PolicySpec.options``), as ``to_dict()``.

**Model** - a subclass of :class:`PolicyModel` (an ``nn.Module``), built as
``Model(spec, train=config, generator=g)``: ``spec`` is the ``learning.spec.PolicySpec``
(sizes, action, goal dims, mask, ``options``, cameras), ``train`` the ``TrainConfig`` while
training, read as ``learning.spec.TrainingTerms`` (``dropout``, ``action_reg_coef``...; None
when served), ``generator`` draws the initial weights (draw
them all from it: a seed must give the same model, or resume is not bit-identical). It has

- ``normalizer``: the shared :class:`~learning.models.normalizer.Normalizer`; data
  preparation fills its statistics and hands ``loss`` normalised inputs and standardised
  continuous actions, so every family works in normalised space;
- ``history`` / ``chunk_size`` (ints, set in ``__init__`` from its options): past observations
  it conditions on (0 = the current one only) and actions it predicts per step (1 = one).
  Preparation reads them and hands sequence windows instead of rows (see :class:`Batch`);
- ``loss(batch) -> (loss, metrics)``: the scalar to backpropagate, and detached tensors
  that the loop averages once per epoch over their elements and the epoch's steps (each
  name keeps one shape across steps, so a family may hand per-row values such as hits
  and skip a reduction per step) - ``"loss"`` (required: the un-regularised loss
  reported as train/val loss), ``"accuracy"`` for discrete actions, on validation batches
  optionally ``"selection"`` (what the kept best-validation weights minimise, when that is
  not the loss itself), anything else the family wants to show;
- ``serve(observations, goals, history, generator) -> dict[str, Tensor]``: raw inputs
  (B, obs_dim), (B, goal_dim), (B, history, obs_dim) -> the :class:`Prediction` fields, in
  env units. It is what ONNX export traces for the families that export.

The one training loop (:mod:`learning.train.loop`) knows only ``loss`` and ``parameters()``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import TYPE_CHECKING, Any, ClassVar, Self

import numpy as np
import torch
from torch import Tensor, nn

if TYPE_CHECKING:
    from learning.models.normalizer import Normalizer
    from learning.spec import PolicySpec, TrainingTerms


LOSS_GRAD = torch.ones(())
"""The gradient the training loop starts ``loss.backward`` with (a shared float32 1, never
written): a hand-written backward may skip multiplying by it when it receives this tensor."""


@dataclass(frozen=True)
class FamilyConfig:
    """Base of the family configs: dict round trip with unknown keys refused."""

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {}
    """Option overrides per training preset (``conservative``, ``aggressive``); the field
    defaults are the ``standard`` sizes. A request's own options win over them."""
    STORED_DEFAULTS: ClassVar[dict[str, Any]] = {}
    """Options added after versions were stored, with the value that rebuilds those versions
    as they were trained (``from_stored``), where it differs from the field's default."""

    @classmethod
    def from_stored(cls, d: dict[str, Any]) -> Self:
        """``from_dict`` of a stored spec's options: an option it lacks (stored before the
        option existed) takes its ``STORED_DEFAULTS`` value."""
        return cls.from_dict({**cls.STORED_DEFAULTS, **d})

    @classmethod
    def from_dict(cls, d: Any) -> Self:
        """This family's config from a dict (or another family's config), typed as the subclass."""
        if isinstance(d, cls):
            return d
        if isinstance(d, FamilyConfig):  # another family's options, e.g. after a policy_type change
            d = d.to_dict()
        if not isinstance(d, dict):
            raise ValueError(f"options: must be an object of {cls.__name__} fields, got {d!r}")
        names = cls.option_names()
        unknown = sorted(set(d) - set(names))
        if unknown:
            allowed = ", ".join(names) or "none"
            raise ValueError(f"{unknown[0]}: unknown option for this policy_type (allowed: {allowed})")
        return cls(**d)

    @classmethod
    def option_names(cls) -> tuple[str, ...]:
        return tuple(sorted(f.name for f in fields(cls)))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (tuples become lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


@dataclass(frozen=True)
class Batch:
    """What data preparation hands ``PolicyModel.loss``: E members x B samples, normalised.

    Rows (``history == 0`` and ``chunk_size == 1``): ``observations`` (E, B, in) and
    ``actions`` (E, B, act) float or (E, B, 1) int64 ids; ``mask`` is None.
    Windows: ``observations`` (E, B, history + 1, in), oldest first, the current one last
    (steps before the episode start repeat its first observation); ``actions``
    (E, B, chunk, act | 1) from the current step on, and ``mask`` (E, B, chunk) bool, False
    where the chunk runs past the episode's end (those targets repeat the last action).
    ``in`` = kept observation features, then the goal columns (goal-conditioned policies).
    """

    observations: Tensor
    actions: Tensor
    mask: Tensor | None = None
    generator: torch.Generator | None = None
    """The training random stream (dropout, sampling noise); None when evaluating."""
    training: bool = True
    """False for validation batches (no dropout or noise; metrics only)."""


@dataclass(frozen=True)
class Prediction:
    """What ``Policy.predict`` returns for a batch of B observations."""

    actions: np.ndarray
    """(B, act_dim) float32 (continuous) or (B,) int64 (discrete): the policy's action."""
    std: np.ndarray | None = None
    """Continuous: (B, act_dim) float32 spread of the members' actions (zeros for one member)."""
    probabilities: np.ndarray | None = None
    """Discrete: (B, num_actions) float32 action probabilities averaged over members."""
    entropy: np.ndarray | None = None
    """Discrete: (B,) float32 entropy (nats) of the averaged probabilities."""
    agreement: np.ndarray | None = None
    """Discrete: (B,) float32 fraction of members whose argmax is the ensemble's action."""
    action_chunks: np.ndarray | None = None
    """Chunked families: (B, chunk, act_dim) float32; ``actions`` is each chunk's first step."""
    mode_weights: np.ndarray | None = None
    """``gmm``: (B, E*K) float32 weights of the (ensemble-pooled) mixture components."""


class PolicyModel(nn.Module):
    """Base class of every family's model; see the module docstring for the contract."""

    normalizer: Normalizer
    history: int = 0
    """Past observations the model conditions on (0: the current observation only)."""
    chunk_size: int = 1
    """Actions predicted per step (1: one action)."""
    exports_onnx: ClassVar[bool] = False
    """Whether ``serve`` can be traced to ONNX."""
    stochastic: ClassVar[bool] = False
    """Whether ``serve`` samples even without a generator (rollouts then seed one)."""

    def __init__(
        self,
        spec: PolicySpec,
        *,
        train: TrainingTerms | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        self.spec = spec
        self.train_config = train

    @property
    def discrete(self) -> bool:
        return self.spec.action.type == "discrete"

    def loss(self, batch: Batch) -> tuple[Tensor, dict[str, Tensor]]:
        raise NotImplementedError

    def serve(
        self,
        observations: Tensor,
        goals: Tensor | None = None,
        history: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> dict[str, Tensor]:
        raise NotImplementedError

    def predict(
        self,
        observations: Tensor,
        goals: Tensor | None = None,
        history: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> Prediction:
        """``serve`` without autograd, as numpy arrays."""
        with torch.inference_mode():
            out = self.serve(observations, goals, history, generator)
        return Prediction(**{k: v.contiguous().numpy() for k, v in out.items()})

    def load_v1_state(self, tensors: dict[str, Tensor]) -> dict[str, Tensor]:
        """Tensor names of a format-version-1 artifact -> this model's; only ``mlp`` has any."""
        raise ValueError(f"policy weights: format version 1 holds no {self.spec.policy_type} policy")
