"""Data preparation for ``train_bc``: validated inputs -> training-ready tensors.

``prepare`` runs once per training: the episode train/validation split, hindsight goals,
the normalisation statistics (computed on the training rows only and written into the
model's ``normalizer``), the augmentation's noisy copies and, for a model with a
``history`` or a ``chunk_size`` > 1, the sequence windows of every row (``Windows``).
The loop in ``learning.train.loop`` only ever sees the resulting ``TrainingData``.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import Tensor

from learning.data.demonstrations import ActionSpec, Demonstrations
from learning.models.base import PolicyModel
from learning.models.registry import build_model, get_family
from learning.spec import PolicySpec
from learning.train.config import TrainConfig


@dataclass(frozen=True)
class Windows:
    """Per row of a split, the rows that form its sequence window (within its episode)."""

    history: Tensor  # (N, history + 1) int64, oldest first; before the start: the first row
    chunk: Tensor  # (N, chunk) int64, from the row on; past the end: the last row
    mask: Tensor  # (N, chunk) bool, False past the episode's end


@dataclass(frozen=True)
class TrainingData:
    """Training-ready tensors: normalised network inputs and (standardised) targets."""

    train_x: Tensor  # (N, input_dim)
    train_y: Tensor  # (N, act_dim) float32 standardised, or (N,) int64
    val_x: Tensor | None  # (V, input_dim)
    val_y: Tensor | None
    observation_features: int  # the first columns of x that come from observations
    notes: tuple[str, ...]
    train_windows: Windows | None = None  # None: the model takes rows
    val_windows: Windows | None = None
    frames: dict[str, Tensor] | None = None  # camera -> (T, H, W, C) uint8, the dataset's own
    train_frames: Tensor | None = None  # (N,) int64: the dataset row of each training row
    val_frames: Tensor | None = None  # (V,) int64


def windows(episode_ids: np.ndarray, history: int, chunk: int) -> Windows:
    """Windows of rows whose episodes are contiguous runs of ``episode_ids``, in time order."""
    n = len(episode_ids)
    rows = np.arange(n)
    first = np.r_[True, episode_ids[1:] != episode_ids[:-1]]
    last = np.r_[episode_ids[1:] != episode_ids[:-1], True]
    start = np.maximum.accumulate(np.where(first, rows, 0))  # (N,) first row of the episode
    end = np.minimum.accumulate(np.where(last, rows, n - 1)[::-1])[::-1]  # (N,) its last row
    past = np.maximum(rows[:, None] + np.arange(-history, 1), start[:, None])  # (N, h + 1)
    ahead = rows[:, None] + np.arange(chunk)  # (N, chunk)
    return Windows(
        history=torch.from_numpy(past.astype(np.int64)),
        chunk=torch.from_numpy(np.minimum(ahead, end[:, None]).astype(np.int64)),
        mask=torch.from_numpy(ahead <= end[:, None]),
    )


def check_inputs(config: TrainConfig, demos: Demonstrations, goal_dims: Sequence[int]) -> tuple[int, ...]:
    """``goal_dims`` as a tuple of ints, once demos, goal dims and observation mask are checked."""
    spec = demos.action_spec
    if spec.type == "none" or demos.actions is None:
        raise ValueError("demos: observation-only data has no actions to clone (use bco)")
    if demos.num_transitions == 0:
        raise ValueError("demos: no transitions")
    dims = tuple(goal_dims)
    obs_dim = demos.observation_dim
    in_range = all(isinstance(i, int | np.integer) and 0 <= i < obs_dim for i in dims)
    if not in_range or len(set(dims)) != len(dims):
        raise ValueError(f"goal_dims: must be distinct indices in [0, {obs_dim}), got {list(dims)}")
    if any(i >= obs_dim for i in config.observation_mask):
        raise ValueError(
            f"observation_mask: indices must be < observation_dim {obs_dim}, "
            f"got {list(config.observation_mask)}"
        )
    if len(config.observation_mask) == obs_dim and not demos.images:
        raise ValueError("observation_mask: masks every observation feature")
    get_family(config.policy_type).check_actions(config.policy_type, spec.type)
    return tuple(int(i) for i in dims)


def _split(demos: Demonstrations, val_split: float, seed: int) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Row indices (train, val): whole episodes go to validation; one episode splits rows."""
    rng = np.random.default_rng(seed)
    rows = np.arange(demos.num_transitions)
    n_ep = demos.num_episodes
    if val_split == 0:
        return rows, rows[:0], ["val_split is 0: no validation, the last weights are kept"]
    if n_ep >= 2:
        n_val = min(n_ep - 1, max(1, round(val_split * n_ep)))
        val_eps = rng.choice(n_ep, size=n_val, replace=False)
        is_val = np.isin(demos.episode_ids, val_eps)
        return rows[~is_val], rows[is_val], [f"validation: {n_val} of {n_ep} episodes held out"]
    if demos.num_transitions < 2:
        return rows, rows[:0], ["a single transition: no validation, the last weights are kept"]
    n_val = min(demos.num_transitions - 1, max(1, round(val_split * demos.num_transitions)))
    perm = rng.permutation(demos.num_transitions)
    return (
        np.sort(perm[n_val:]),
        np.sort(perm[:n_val]),
        [f"only one episode: validation uses {n_val} random transitions, not episodes"],
    )


def _final_step_goals(demos: Demonstrations, goal_dims: tuple[int, ...]) -> np.ndarray:
    """(T, goal_dim): each transition's goal is its episode's last observation at goal_dims."""
    last_rows = np.array([s.stop - 1 for s in demos.episode_slices()])
    return demos.observations[last_rows[demos.episode_ids]][:, list(goal_dims)]


def _standardization(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Column (mean, std, constant-column indices) in float64.

    A column whose std is below float32 resolution of its magnitude
    (1e-6 * max(|mean|, 1e-2)) is treated as constant: centred but not scaled (std 1),
    so a feature that never moved in the demos cannot blow up inputs at predict time.
    Narrow but real variation (e.g. 1e-3 around upright) is standardised normally.
    """
    x = x.astype(np.float64)
    mean, std = x.mean(axis=0), x.std(axis=0)
    constant = std <= 1e-6 * np.maximum(np.abs(mean), 1e-2)
    return mean, np.where(constant, 1.0, std), np.flatnonzero(constant)


def _action_spec(
    config: TrainConfig, demos: Demonstrations, train_rows: np.ndarray, notes: list[str]
) -> ActionSpec:
    spec, actions = demos.action_spec, demos.actions
    assert actions is not None
    if spec.type == "discrete":
        ids = actions.reshape(-1)
        if not np.issubdtype(ids.dtype, np.integer):
            raise ValueError("demos: discrete actions must be integers")
        n = int(spec.num_actions or int(ids.max()) + 1)
        if ids.min() < 0 or ids.max() >= n:
            raise ValueError(f"demos: discrete actions must be in [0, {n})")
        return replace(spec, dim=1, num_actions=n)
    dim = actions.reshape(len(actions), -1).shape[1]
    if spec.dim and spec.dim != dim:
        raise ValueError(f"demos: actions have {dim} columns, action_spec.dim is {spec.dim}")
    spec = replace(spec, dim=dim)
    if config.bound_actions:
        low, high = spec.low, spec.high
        if low is None or high is None:
            acts = actions.reshape(len(actions), -1)[train_rows]
            low, high = acts.min(axis=0).tolist(), acts.max(axis=0).tolist()
            notes.append("bound_actions: the action spec has no bounds, using the data range")
        if len(low) != dim or len(high) != dim or not np.isfinite(low + high).all():
            raise ValueError("bound_actions: needs finite action bounds for every dimension")
        spec = replace(spec, low=[float(v) for v in low], high=[float(v) for v in high])
    return spec


def prepare(
    config: TrainConfig, demos: Demonstrations, goal_dims: tuple[int, ...], generator: torch.Generator
) -> tuple[PolicySpec, PolicyModel, TrainingData]:
    """The policy spec, its freshly initialised model (normalisation buffers filled from the
    training rows) and the training-ready tensors; ``generator`` draws the initial weights."""
    train_rows, val_rows, notes = _split(demos, config.val_split, config.seed)
    action = _action_spec(config, demos, train_rows, notes)
    if config.bound_actions and action.type == "discrete":
        notes.append("bound_actions has no effect on discrete actions")
    spec = PolicySpec(
        observation_dim=demos.observation_dim,
        action=action,
        hidden_dims=config.hidden_dims,
        activation=config.activation,
        ensemble_size=config.ensemble_size,
        goal_dims=goal_dims,
        observation_mask=config.observation_mask,
        bound_actions=config.bound_actions and action.type == "continuous",
        policy_type=config.policy_type,
        options=config.family_options.to_dict(),
        images=demos.image_shapes,
        image_encoder=config.image_encoder,
    )
    model = build_model(spec, train=config, generator=generator)
    network = model.normalizer
    obs = torch.from_numpy(np.ascontiguousarray(demos.observations, dtype=np.float32))
    goals = torch.from_numpy(_final_step_goals(demos, goal_dims).astype(np.float32))
    raw = torch.cat([obs.index_select(1, network.observation_index), goals], 1).numpy()
    if config.normalize_observations:
        mean, std, constant = _standardization(raw[train_rows])
        network.input_mean.copy_(torch.from_numpy(mean))
        network.input_std.copy_(torch.from_numpy(std))
        if len(constant):
            notes.append(f"constant input features (not scaled): {constant.tolist()}")
    x = network.inputs(obs, goals if goal_dims else None)  # (T, input_dim)
    assert demos.actions is not None
    if network.discrete:
        y = torch.from_numpy(demos.actions.reshape(-1).astype(np.int64))
    else:
        acts = demos.actions.reshape(len(demos.actions), -1).astype(np.float32)
        if config.normalize_observations:
            mean, std, _ = _standardization(acts[train_rows])
            network.action_mean.copy_(torch.from_numpy(mean))
            network.action_std.copy_(torch.from_numpy(std))
        y = (torch.from_numpy(acts) - network.action_mean) / network.action_std
    kept = int(network.observation_index.numel())
    train_x, train_y = _augment(config, x[train_rows], y[train_rows], kept, notes)
    has_val = len(val_rows) > 0
    train_windows = val_windows = None
    if model.history > 0 or model.chunk_size > 1:
        train_windows = _copied(
            windows(demos.episode_ids[train_rows], model.history, model.chunk_size), len(train_rows),
            config.augmentation.copies,
        )  # fmt: skip
        if has_val:
            val_windows = windows(demos.episode_ids[val_rows], model.history, model.chunk_size)
    data = TrainingData(
        train_x=train_x.contiguous(),
        train_y=train_y.contiguous(),
        val_x=x[val_rows].contiguous() if has_val else None,
        val_y=y[val_rows].contiguous() if has_val else None,
        observation_features=kept,
        notes=tuple(notes),
        train_windows=train_windows,
        val_windows=val_windows,
        **_frames(demos, train_rows, val_rows, config.augmentation.copies),
    )
    return spec, model, data


def _frames(demos: Demonstrations, train_rows: np.ndarray, val_rows: np.ndarray, copies: int) -> dict:
    """The camera frames as uint8 tensors over the dataset's own arrays (no copy, no floats),
    and per training / validation row the dataset row whose frames it has."""
    if not demos.images:
        return {}
    with warnings.catch_warnings():  # stored frames are mapped read-only; nothing writes to them
        warnings.simplefilter("ignore", UserWarning)
        frames = {cam: torch.from_numpy(f) for cam, f in demos.images.items()}
    train = torch.from_numpy(np.tile(train_rows.astype(np.int64), copies + 1))
    val = torch.from_numpy(val_rows.astype(np.int64)) if len(val_rows) else None
    return {"frames": frames, "train_frames": train, "val_frames": val}


def _copied(w: Windows, rows: int, copies: int) -> Windows:
    """The windows of the augmentation's copies point into their own copy of the rows."""
    if copies == 0:
        return w
    offsets = [k * rows for k in range(copies + 1)]
    return Windows(
        history=torch.cat([w.history + o for o in offsets]),
        chunk=torch.cat([w.chunk + o for o in offsets]),
        mask=w.mask.repeat(copies + 1, 1),
    )


def _augment(config: TrainConfig, x: Tensor, y: Tensor, kept: int, notes: list[str]) -> tuple[Tensor, Tensor]:
    """Append ``copies`` noisy copies (noise on the normalised observation columns only)."""
    aug = config.augmentation
    if aug.copies == 0:
        return x, y
    gen = torch.Generator().manual_seed(config.seed + 1)  # independent of the training stream
    copies = x.repeat(aug.copies, 1)  # (copies * N, input_dim)
    copies[:, :kept] += aug.noise_std * torch.randn(copies.shape[0], kept, generator=gen)
    notes.append(f"augmentation: {aug.copies} noisy copies of {len(x)} training transitions")
    return torch.cat([x, copies]), torch.cat([y, y.repeat(aug.copies, *([1] * (y.dim() - 1)))])
