"""The servable policy: predict with uncertainty, save to and load from safetensors + JSON."""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import safetensors.torch
import torch
from safetensors import SafetensorError

from learning.data.demonstrations import ActionSpec
from learning.models.mlp import PolicyNetwork, reduce_ensemble
from learning.train.config import ACTIVATIONS, MAX_ENSEMBLE_SIZE

FORMAT = "bcserve-policy"
FORMAT_VERSION = 1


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

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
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
        if d.get("format_version") != FORMAT_VERSION:
            raise ValueError(
                f"policy config: format_version {d.get('format_version')!r} is not supported "
                f"(expected {FORMAT_VERSION})"
            )
        try:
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

    def build_network(self, generator: torch.Generator | None = None) -> PolicyNetwork:
        return PolicyNetwork(
            observation_dim=self.observation_dim,
            action=self.action,
            hidden_dims=self.hidden_dims,
            activation=self.activation,
            ensemble_size=self.ensemble_size,
            goal_dims=self.goal_dims,
            observation_mask=self.observation_mask,
            bound_actions=self.bound_actions,
            generator=generator,
        )


def _int(v: Any, name: str, low: int, high: int | None = None) -> int:
    if not isinstance(v, int) or isinstance(v, bool) or v < low or (high is not None and v > high):
        raise ValueError(f"policy config: {name} has an invalid value {v!r}")
    return v


@dataclass(frozen=True)
class Prediction:
    """What ``Policy.predict`` returns for a batch of B observations."""

    actions: np.ndarray
    """(B, act_dim) float32 (continuous) or (B,) int64 (discrete): the ensemble's action."""
    std: np.ndarray | None = None
    """Continuous: (B, act_dim) float32 spread of the members' actions (zeros for one member)."""
    probabilities: np.ndarray | None = None
    """Discrete: (B, num_actions) float32 action probabilities averaged over members."""
    entropy: np.ndarray | None = None
    """Discrete: (B,) float32 entropy (nats) of the averaged probabilities."""
    agreement: np.ndarray | None = None
    """Discrete: (B,) float32 fraction of members whose argmax is the ensemble's action."""


class Policy:
    """A trained (ensemble) policy: a ``PolicySpec`` plus a ``PolicyNetwork`` with its weights."""

    def __init__(self, spec: PolicySpec, network: PolicyNetwork) -> None:
        self.spec = spec
        self.network = network.eval()

    @property
    def goal_conditioned(self) -> bool:
        return bool(self.spec.goal_dims)

    def predict(self, observations: np.ndarray, goals: np.ndarray | None = None) -> Prediction:
        """Actions and uncertainty for (B, obs_dim) observations [and (B, goal_dim) goals]."""
        obs = _as_batch(observations, "observations", self.spec.observation_dim)
        goal_t = None
        if self.goal_conditioned:
            if goals is None:
                raise ValueError(
                    f"goals: this policy is goal-conditioned (goal_dims {list(self.spec.goal_dims)}); "
                    "pass one goal per observation"
                )
            goal_t = _as_batch(goals, "goals", len(self.spec.goal_dims))
            if goal_t.shape[0] != obs.shape[0]:
                raise ValueError(f"goals: got {goal_t.shape[0]} goals for {obs.shape[0]} observations")
        elif goals is not None:
            raise ValueError("goals: this policy is not goal-conditioned")
        with torch.inference_mode():
            out = reduce_ensemble(self.network(obs, goal_t), self.network.discrete)
        arrays = {k: v.numpy() for k, v in out.items()}
        return Prediction(**arrays)

    def to_files(self) -> tuple[bytes, str]:
        """(safetensors bytes of all weights and normalisation buffers, JSON config)."""
        tensors = {k: v.detach().contiguous() for k, v in self.network.state_dict().items()}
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
        network = spec.build_network()
        tensors = load_safetensors(weights, "policy weights")
        load_state(network, tensors, "policy weights")
        return cls(spec, network)


def _as_batch(values: Any, name: str, width: int) -> torch.Tensor:
    try:
        arr = np.asarray(values, dtype=np.float32)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: must be numbers") from None
    if arr.ndim != 2 or arr.shape[1] != width:
        raise ValueError(f"{name}: expected shape (batch, {width}), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: contains NaN or Inf")
    return torch.from_numpy(np.ascontiguousarray(arr))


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
