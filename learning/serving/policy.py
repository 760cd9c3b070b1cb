"""The servable policy: predict with uncertainty, save to and load from safetensors + JSON."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import safetensors.torch
import torch

from learning.models.base import PolicyModel, Prediction
from learning.models.registry import build_model, spec_from_dict
from learning.serving.small_batch import SmallBatchMLP
from learning.spec import FORMAT, PolicySpec
from learning.tensor_files import load_safetensors, load_state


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
        observations: np.ndarray | None,
        goals: np.ndarray | None = None,
        history: np.ndarray | None = None,
        seed: int | None = None,
        images: dict[str, np.ndarray] | None = None,
        image_history: dict[str, np.ndarray] | None = None,
    ) -> Prediction:
        """Actions and uncertainty for (B, obs_dim) observations [and (B, goal_dim) goals,
        (B, history, obs_dim) past observations (oldest first) for a model that takes a
        history, and a ``seed`` for a stochastic family's sampling]. A policy with cameras
        also takes ``images`` {cam: (B, H, W, C) uint8} and, with a history,
        ``image_history`` {cam: (B, history, H, W, C) uint8}; ``observations`` may be None
        when it has no state."""
        if observations is None and self.spec.observation_dim == 0 and images:
            observations = np.zeros((len(next(iter(images.values()))), 0), dtype=np.float32)
        if observations is None:
            raise ValueError(f"observations: required ({self.spec.observation_dim} state values a row)")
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
        frames = self._frames(images, obs.shape[0])
        past_frames = self._image_history(image_history, obs.shape[0])
        if self._small is not None and self._small.fits(obs.shape[0]):
            return self._small.predict(obs, goal_t)
        generator = None if seed is None else torch.Generator().manual_seed(seed)
        return self.model.predict(
            torch.from_numpy(obs),
            None if goal_t is None else torch.from_numpy(goal_t),
            history_t,
            generator,
            frames,
            past_frames,
        )

    def _frames(self, images: Any, batch: int) -> dict[str, torch.Tensor] | None:
        """{cam: (B, H, W, C) uint8} checked against the policy's cameras, as tensors."""
        expected = self.spec.images
        if not expected:
            if images:
                raise ValueError("images: this policy takes no camera frames")
            return None
        _check_cameras("images", images if isinstance(images, dict) else {}, expected)
        return {cam: _frame_tensor(f"images.{cam}", images[cam], (batch, *expected[cam])) for cam in expected}

    def _image_history(self, image_history: Any, batch: int) -> dict[str, torch.Tensor] | None:
        steps, expected = self.model.history, self.spec.images
        if steps == 0 or not expected:
            if image_history:
                raise ValueError("image_history: this policy takes no frame history")
            return None
        if image_history is None:
            return None  # the current frame is repeated, as training pads an episode's start
        if not isinstance(image_history, dict):
            raise ValueError(f"image_history: this policy needs the last {steps} frames of each camera")
        _check_cameras("image_history", image_history, expected)
        return {
            cam: _frame_tensor(f"image_history.{cam}", image_history[cam], (batch, steps, *expected[cam]))
            for cam in expected
        }

    def _history(self, history: Any, batch: int) -> torch.Tensor | None:
        steps = self.model.history
        if steps == 0:
            if history is not None:
                raise ValueError(f"history: this {self.spec.policy_type} policy takes no observation history")
            return None
        if history is None and self.spec.observation_dim == 0:
            return torch.zeros(batch, steps, 0)  # no state: the frames carry the history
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
        spec = spec_from_dict(config)
        model = build_model(spec)
        tensors = load_safetensors(weights, "policy weights")
        if config["format_version"] == 1:
            tensors = model.load_v1_state(tensors)
        load_state(model, tensors, "policy weights")
        return cls(spec, model)


def _check_cameras(name: str, given: dict, expected: dict[str, tuple[int, int, int]]) -> None:
    missing = sorted(set(expected) - set(given))
    if missing:
        raise ValueError(f"{name}: missing camera {missing[0]!r} (expected: {', '.join(expected)})")
    unknown = sorted(set(given) - set(expected))
    if unknown:
        raise ValueError(f"{name}: unknown camera {unknown[0]!r} (expected: {', '.join(expected)})")


def _frame_tensor(name: str, values: Any, shape: tuple[int, ...]) -> torch.Tensor:
    """A uint8 array of exactly ``shape``, as a tensor; ValueError naming ``name`` otherwise."""
    try:
        arr = np.asarray(values)
    except ValueError:  # ragged nested lists
        raise ValueError(f"{name}: frames of different sizes; expected {shape}") from None
    if arr.dtype != np.uint8:
        in_range = arr.size == 0 or (arr.min() >= 0 and arr.max() <= 255)
        if not np.issubdtype(arr.dtype, np.integer) or not in_range:
            raise ValueError(f"{name}: frames must be uint8 (0..255), got {arr.dtype}")
        arr = arr.astype(np.uint8)
    if arr.shape != shape:
        raise ValueError(f"{name}: expected shape {shape} (rows, [history,] H, W, C), got {arr.shape}")
    return torch.from_numpy(np.ascontiguousarray(arr))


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
