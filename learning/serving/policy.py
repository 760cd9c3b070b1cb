"""The servable policy: predict with uncertainty, save to and load from safetensors + JSON."""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import safetensors.torch
import torch
from safetensors import SafetensorError

if TYPE_CHECKING:
    from learning.train.config import TrainConfig

from learning.data.demonstrations import ActionSpec
from learning.models.base import PolicyModel, Prediction
from learning.models.mlp import ACTIVATIONS
from learning.models.registry import DEFAULT_POLICY_TYPE, get_family
from learning.serving.small_batch import SmallBatchMLP
from learning.train.config import MAX_ENSEMBLE_SIZE

FORMAT = "bcserve-policy"
FORMAT_VERSION = 2
"""2 added ``policy_type`` and ``options`` (and nests the normaliser's tensors under
``normalizer.``); version-1 artifacts load as ``mlp`` policies."""
READABLE_VERSIONS = (1, 2)


@dataclass(frozen=True)
class PolicySpec:
    """Everything needed to rebuild a policy's network; its JSON is the artifact's config file."""

    observation_dim: int
    """Length of the raw observation vector the policy takes."""
    action: ActionSpec
    """Kind, size and bounds of the actions it returns."""
    hidden_dims: tuple[int, ...]
    """Hidden-layer widths of every member."""
    activation: str = "relu"
    """Hidden-layer non-linearity."""
    ensemble_size: int = 1
    """Number of members."""
    goal_dims: tuple[int, ...] = ()
    """Observation indices that formed the goal in training; non-empty = goal-conditioned."""
    observation_mask: tuple[int, ...] = ()
    """Observation indices the network ignores."""
    bound_actions: bool = False
    """Continuous actions are tanh-squashed into [action.low, action.high]."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Free-form JSON stored alongside (e.g. the training config); not used for prediction."""
    policy_type: str = DEFAULT_POLICY_TYPE
    """The policy family (``learning.models.registry``)."""
    options: dict[str, Any] = field(default_factory=dict)
    """The family's options (its ``FamilyConfig.to_dict()``)."""

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "policy_type": self.policy_type,
            "options": self.options,
            "observation_dim": self.observation_dim,
            "action": self.action.to_dict(),
            "goal_dims": list(self.goal_dims),
            "observation_mask": list(self.observation_mask),
            "hidden_dims": list(self.hidden_dims),
            "activation": self.activation,
            "bound_actions": self.bound_actions,
            "ensemble_size": self.ensemble_size,
            "extra": self.extra,
        }

    @classmethod
    def from_dict(cls, d: Any) -> PolicySpec:
        """Parse and check a config dict; any problem is a ValueError saying which field."""
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise ValueError(f"policy config: not a {FORMAT} config")
        version = d.get("format_version")
        if version not in READABLE_VERSIONS:
            raise ValueError(
                f"policy config: format_version {version!r} is not supported "
                f"(readable: {', '.join(map(str, READABLE_VERSIONS))})"
            )
        try:
            policy_type = DEFAULT_POLICY_TYPE if version == 1 else d["policy_type"]
            options = {} if version == 1 else d["options"]
            family = get_family(policy_type)
            options = family.config.from_stored(options).to_dict()
            spec = cls(
                observation_dim=_int(d["observation_dim"], "observation_dim", 1),
                action=ActionSpec.from_dict(d["action"]),
                hidden_dims=tuple(_int(v, "hidden_dims", 1) for v in d["hidden_dims"]),
                activation=d["activation"],
                ensemble_size=_int(d["ensemble_size"], "ensemble_size", 1, MAX_ENSEMBLE_SIZE),
                goal_dims=tuple(_int(v, "goal_dims", 0) for v in d["goal_dims"]),
                observation_mask=tuple(_int(v, "observation_mask", 0) for v in d["observation_mask"]),
                bound_actions=bool(d["bound_actions"]),
                extra=dict(d.get("extra") or {}),
                policy_type=policy_type,
                options=options,
            )
        except (KeyError, TypeError, AttributeError) as e:
            raise ValueError(f"policy config: missing or malformed field ({e!r})") from None
        if spec.activation not in ACTIVATIONS:
            raise ValueError(f"policy config: activation {spec.activation!r} is not supported")
        if any(i >= spec.observation_dim for i in spec.goal_dims + spec.observation_mask):
            raise ValueError("policy config: goal_dims/observation_mask exceed observation_dim")
        if spec.action.type == "discrete" and not (spec.action.num_actions or 0) >= 1:
            raise ValueError("policy config: discrete action without num_actions")
        if spec.action.type == "continuous" and spec.action.dim < 1:
            raise ValueError("policy config: continuous action without dim")
        return spec

    def build_model(
        self, *, train: TrainConfig | None = None, generator: torch.Generator | None = None
    ) -> PolicyModel:
        """A fresh model of this spec's family (``generator`` draws the initial weights)."""
        return get_family(self.policy_type).model(self, train=train, generator=generator)


def _int(v: Any, name: str, low: int, high: int | None = None) -> int:
    if not isinstance(v, int) or isinstance(v, bool) or v < low or (high is not None and v > high):
        raise ValueError(f"policy config: {name} has an invalid value {v!r}")
    return v


class Policy:
    """A trained policy: a ``PolicySpec`` plus the model of its family, with its weights."""

    def __init__(self, spec: PolicySpec, model: PolicyModel) -> None:
        self.spec = spec
        self.model = model.eval()
        self._small = SmallBatchMLP.of(model)
        """numpy forward for a few observations (``mlp`` only); None: always torch."""

    @property
    def goal_conditioned(self) -> bool:
        return bool(self.spec.goal_dims)

    def predict(
        self,
        observations: np.ndarray,
        goals: np.ndarray | None = None,
        history: np.ndarray | None = None,
        seed: int | None = None,
    ) -> Prediction:
        """Actions and uncertainty for (B, obs_dim) observations [and (B, goal_dim) goals,
        (B, history, obs_dim) past observations (oldest first) for a model that takes a
        history, and a ``seed`` for a stochastic family's sampling]."""
        obs = _checked(observations, "observations", self.spec.observation_dim)
        goal_t = None
        if self.goal_conditioned:
            if goals is None:
                raise ValueError(
                    f"goals: this policy is goal-conditioned (goal_dims {list(self.spec.goal_dims)}); "
                    "pass one goal per observation"
                )
            goal_t = _checked(goals, "goals", len(self.spec.goal_dims))
            if goal_t.shape[0] != obs.shape[0]:
                raise ValueError(f"goals: got {goal_t.shape[0]} goals for {obs.shape[0]} observations")
        elif goals is not None:
            raise ValueError("goals: this policy is not goal-conditioned")
        history_t = self._history(history, obs.shape[0])
        if self._small is not None and self._small.fits(obs.shape[0]):
            return self._small.predict(obs, goal_t)
        generator = None if seed is None else torch.Generator().manual_seed(seed)
        return self.model.predict(
            torch.from_numpy(obs), None if goal_t is None else torch.from_numpy(goal_t), history_t, generator
        )

    def _history(self, history: Any, batch: int) -> torch.Tensor | None:
        steps = self.model.history
        if steps == 0:
            if history is not None:
                raise ValueError(f"history: this {self.spec.policy_type} policy takes no observation history")
            return None
        if history is None:
            raise ValueError(f"history: this policy needs the last {steps} observations of each episode")
        try:
            arr = np.asarray(history, dtype=np.float32)
        except (TypeError, ValueError):
            raise ValueError("history: must be numbers") from None
        if arr.shape != (batch, steps, self.spec.observation_dim):
            raise ValueError(
                f"history: expected shape ({batch}, {steps}, {self.spec.observation_dim}), got {arr.shape}"
            )
        if not np.isfinite(arr).all():
            raise ValueError("history: contains NaN or Inf")
        return torch.from_numpy(np.ascontiguousarray(arr))

    def to_files(self) -> tuple[bytes, str]:
        """(safetensors bytes of all weights and normalisation buffers, JSON config)."""
        tensors = {k: v.detach().contiguous() for k, v in self.model.state_dict().items()}
        data = safetensors.torch.save(tensors, metadata={"format": FORMAT})
        return data, json.dumps(self.spec.to_dict(), sort_keys=True)

    @classmethod
    def from_files(cls, weights: bytes, config_json: str) -> Policy:
        """Rebuild from ``to_files`` output; corrupted or mismatched files raise ValueError."""
        try:
            config = json.loads(config_json)
        except (TypeError, ValueError) as e:
            raise ValueError(f"policy config: not valid JSON ({e})") from None
        spec = PolicySpec.from_dict(config)
        model = spec.build_model()
        tensors = load_safetensors(weights, "policy weights")
        if config["format_version"] == 1:
            tensors = model.load_v1_state(tensors)
        load_state(model, tensors, "policy weights")
        return cls(spec, model)


def _checked(values: Any, name: str, width: int) -> np.ndarray:
    """(batch, width) finite float32, C-contiguous; anything else is a ValueError naming it."""
    try:
        arr = np.asarray(values, dtype=np.float32)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: must be numbers") from None
    if arr.ndim != 2 or arr.shape[1] != width:
        raise ValueError(f"{name}: expected shape (batch, {width}), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: contains NaN or Inf")
    return np.ascontiguousarray(arr)


def load_safetensors(data: bytes, what: str) -> dict[str, torch.Tensor]:
    """safetensors bytes -> tensors; anything unreadable is a ValueError."""
    try:
        return safetensors.torch.load(bytes(data))
    except (SafetensorError, ValueError, TypeError, RuntimeError, OverflowError) as e:
        raise ValueError(f"{what}: not a readable safetensors file ({e})") from None


def safetensors_metadata(data: bytes, what: str) -> dict[str, str]:
    """The ``__metadata__`` of safetensors bytes (the header is 8-byte length + JSON)."""
    try:
        (n,) = struct.unpack("<Q", bytes(data[:8]))
        header = json.loads(bytes(data[8 : 8 + n]))
        meta = header.get("__metadata__") or {}
        if not isinstance(meta, dict):
            raise ValueError("metadata is not an object")
        return meta
    except (struct.error, ValueError, AttributeError) as e:
        raise ValueError(f"{what}: not a readable safetensors file ({e})") from None


def load_state(module: torch.nn.Module, tensors: dict[str, torch.Tensor], what: str) -> None:
    """Copy tensors into ``module``'s state, insisting on the same names, shapes and finiteness."""
    state = module.state_dict()
    missing, unexpected = sorted(set(state) - set(tensors)), sorted(set(tensors) - set(state))
    if missing or unexpected:
        raise ValueError(
            f"{what}: tensors do not match the config (missing {missing}, unexpected {unexpected})"
        )
    for name, target in state.items():
        t = tensors[name]
        if t.shape != target.shape or t.dtype != target.dtype:
            raise ValueError(
                f"{what}: {name} is {t.dtype}{list(t.shape)}, expected {target.dtype}{list(target.shape)}"
            )
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise ValueError(f"{what}: {name} contains NaN or Inf")
        if not t.is_floating_point() and not torch.equal(t, target):
            raise ValueError(f"{what}: {name} does not match the config")
    with torch.no_grad():
        for name, target in state.items():
            target.copy_(tensors[name])
