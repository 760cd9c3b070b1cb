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

from dataclasses import asdict, dataclass, fields, replace
from typing import TYPE_CHECKING, Any, ClassVar, Self

import numpy as np
import torch
from torch import Tensor, nn

from learning.models.vision import CameraEncoders
from learning.models.windows import frame_window, observation_window

if TYPE_CHECKING:
    from learning.models.normalizer import Normalizer
    from learning.spec import PolicySpec, TrainingTerms


LOSS_GRAD = torch.ones(())
"""The gradient the training loop starts ``loss.backward`` with (a shared float32 1, never
written): a hand-written backward may skip multiplying by it when it receives this tensor
(``is_loss_grad``; on another device the loop starts with ``loss_grad(device)``)."""
_LOSS_GRADS: dict[torch.device, Tensor] = {LOSS_GRAD.device: LOSS_GRAD}


def loss_grad(device: torch.device) -> Tensor:
    """``LOSS_GRAD`` on ``device`` (one shared tensor per device)."""
    if device not in _LOSS_GRADS:
        _LOSS_GRADS[device] = torch.ones((), device=device)
    return _LOSS_GRADS[device]


def is_loss_grad(grad: Tensor) -> bool:
    """Whether ``grad`` is the loop's shared 1 (``LOSS_GRAD`` or its copy on another device)."""
    return grad is LOSS_GRAD or grad is _LOSS_GRADS.get(grad.device)


@dataclass(frozen=True)
class FamilyConfig:
    """Base of the family configs: dict round trip with unknown keys refused."""

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {}
    """Option overrides per training preset (``conservative``, ``aggressive``); the field
    defaults are the ``standard`` sizes. A request's own options win over them."""
    TRAINING: ClassVar[dict[str, Any]] = {}
    """The family's own defaults of common training options: its length, ``epochs`` or
    ``max_steps`` (used when a request sends neither), and others such as ``keep_best`` (used
    unless the request sends them). Empty: the preset's 100 epochs, the best epoch kept."""
    STORED_DEFAULTS: ClassVar[dict[str, Any]] = {}
    """Options added after versions were stored, with the value that rebuilds those versions
    as they were trained (``from_stored``), where it differs from the field's default."""
    SMOOTHED_EXECUTION: ClassVar[dict[str, Any] | None] = None
    """A chunked family's default execution for demonstrations that are not a precise function
    of the state (``learning.train.execution``: chosen at the end of training unless the request
    set ``execute_steps`` or ``temporal_ensemble``); None: the family has no choice to make."""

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
    ``in`` = kept observation features, then the goal columns (goal-conditioned policies),
    then, once encoded, the camera features (``PolicyModel.encode``).
    """

    observations: Tensor
    actions: Tensor
    mask: Tensor | None = None
    generator: torch.Generator | None = None
    """The training random stream (dropout, sampling noise); None when evaluating."""
    training: bool = True
    """False for validation batches (no dropout or noise; metrics only)."""
    images: dict[str, Tensor] | None = None
    """Camera frames (E, B[, history + 1], H, W, C) uint8 aligned with ``observations``;
    ``PolicyModel.encode`` turns them into feature columns before ``loss`` sees the batch."""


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
        self.cameras = CameraEncoders(spec.images, spec.image_encoder, generator) if spec.images else None
        """The per-camera image encoders; None for a state-only policy."""

    @property
    def discrete(self) -> bool:
        return self.spec.action.type == "discrete"

    @property
    def input_dim(self) -> int:
        """Width of the network's input: normalised state [+ goal] columns, camera features."""
        return self.normalizer.input_dim + (self.cameras.output_dim if self.cameras is not None else 0)

    def encode(self, batch: Batch) -> Batch:
        """The batch with its camera frames encoded and appended to the observation columns."""
        if self.cameras is None or batch.images is None:
            return batch
        features = self.cameras(batch.images)  # (E or 1, B[, H+1], F)
        features = features.expand(*batch.observations.shape[:-1], -1)  # frames shared by every member
        return replace(batch, observations=torch.cat([batch.observations, features], dim=-1), images=None)

    def inputs(
        self, observations: Tensor, goals: Tensor | None = None, images: dict[str, Tensor] | None = None
    ) -> Tensor:
        """Raw (..., obs_dim) state [+ goals, {cam: (..., H, W, C)} frames] -> (..., input_dim)."""
        x = self.normalizer.inputs(observations, goals)
        if self.cameras is None:
            return x
        if images is None:
            raise ValueError(f"images: this policy needs frames of cameras {self.cameras.names}")
        return torch.cat([x, self.cameras(images)], dim=-1)

    def window_inputs(
        self,
        observations: Tensor,
        goals: Tensor | None,
        history: Tensor | None,
        images: dict[str, Tensor] | None = None,
        image_history: dict[str, Tensor] | None = None,
    ) -> Tensor:
        """Raw current inputs and their ``history`` -> (B, history + 1, input_dim), oldest first
        (see ``learning.models.windows``; frames are windowed the same way)."""
        window = observation_window(observations, history, self.history)  # (B, L+1, obs_dim)
        if goals is not None:
            goals = goals[:, None, :].expand(-1, self.history + 1, -1)  # (B, L+1, goal_dim)
        frames = None
        if images is not None:
            past = image_history or {}
            frames = {cam: frame_window(f, past.get(cam), self.history) for cam, f in images.items()}
        return self.inputs(window, goals, frames)

    def loss(self, batch: Batch) -> tuple[Tensor, dict[str, Tensor]]:
        raise NotImplementedError

    def serve(
        self,
        observations: Tensor,
        goals: Tensor | None = None,
        history: Tensor | None = None,
        generator: torch.Generator | None = None,
        images: dict[str, Tensor] | None = None,
        image_history: dict[str, Tensor] | None = None,
    ) -> dict[str, Tensor]:
        raise NotImplementedError

    def predict(
        self,
        observations: Tensor,
        goals: Tensor | None = None,
        history: Tensor | None = None,
        generator: torch.Generator | None = None,
        images: dict[str, Tensor] | None = None,
        image_history: dict[str, Tensor] | None = None,
    ) -> Prediction:
        """``serve`` without autograd, as numpy arrays."""
        with torch.inference_mode():
            out = self.serve(observations, goals, history, generator, images, image_history)
        return Prediction(**{k: v.contiguous().numpy() for k, v in out.items()})

    def load_v1_state(self, tensors: dict[str, Tensor]) -> dict[str, Tensor]:
        """Tensor names of a format-version-1 artifact -> this model's; only ``mlp`` has any."""
        raise ValueError(f"policy weights: format version 1 holds no {self.spec.policy_type} policy")
