"""A trained policy as a rollout actor: what evaluations, DAgger and benchmarks step envs with.

A single-step policy without history (``mlp``) is a plain batched act function. A mixture
policy (``gmm``) tracks its mode per episode (``ModeTracker``): it stays with the component
nearest the action it took last unless that component's weight falls below ``MODE_FLOOR``.
A chunked or history-conditioned one (``act``, ``diffusion``) runs through a
``ChunkExecutor``: receding horizon or temporal ensembling (the evaluation's choice, else
the policy's default stored in its spec), with the observation history kept per episode.
A policy with cameras (``spec.images``) acts on every vector step's frames
(``act_observed``), and its executor keeps the frame history too. Stochastic sampling
draws from one generator seeded with ``seed``, so an evaluation with the same seed repeats
exactly.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from learning.envs.chunk_execution import ChunkExecutor, Execution
from learning.envs.observed import Observed


def default_execution(options: dict[str, Any]) -> Execution:
    """The policy's stored default: its ``execute_steps`` and ``temporal_ensemble`` options."""
    return Execution(
        execute_steps=int(options.get("execute_steps") or 1),  # null: a spec training did not resolve
        temporal_ensemble=options.get("temporal_ensemble"),
    )


def policy_actor(policy: Any, *, execution: Execution | None = None, seed: int | None = None) -> Any:
    """``policy`` (a ``learning.serving.policy.Policy``) as a batched act function, or an
    episodic ``ChunkExecutor`` where it predicts chunks or takes a history.

    ``execution`` overrides the policy's default for chunked policies (ValueError naming
    the field if it does not fit the chunk size). ``seed`` seeds the sampling of stochastic
    families (``diffusion``); the others act deterministically (``gmm``: its most likely mode).
    Observations come from the env, so they are not re-validated as a request's are.
    """
    model = policy.model
    cameras = dict(policy.spec.images)  # camera -> (H, W, C)
    if getattr(model, "components", None) is not None and not cameras:
        if execution is not None:
            execution.check(1)
        return ModeTracker(model, policy.spec.goal_dims)
    goal_dims = torch.tensor(list(policy.spec.goal_dims), dtype=torch.int64)
    generator = torch.Generator().manual_seed(seed or 0) if model.stochastic else None

    def predict(
        observations: np.ndarray,
        history: np.ndarray | None = None,
        images: dict[str, np.ndarray] | None = None,
        image_history: dict[str, np.ndarray] | None = None,
    ) -> Any:
        obs = torch.from_numpy(np.ascontiguousarray(observations, dtype=np.float32))
        goals = obs.index_select(1, goal_dims) if len(goal_dims) else None
        past = None if history is None else torch.from_numpy(np.ascontiguousarray(history, dtype=np.float32))
        if not cameras:
            return model.predict(obs, goals, past, generator)
        frames = _frames(images or {}, cameras)
        past_frames = None if image_history is None else _frames(image_history, cameras)
        return model.predict(obs, goals, past, generator, images=frames, image_history=past_frames)

    if model.chunk_size == 1 and model.history == 0:
        if execution is not None:
            execution.check(1)
        if cameras:
            return _FrameActor(predict)
        return lambda observations: predict(observations).actions

    def chunks(observations: np.ndarray, history: np.ndarray | None, **frames: Any) -> np.ndarray:
        out = predict(observations, history, **frames)
        return out.action_chunks if out.action_chunks is not None else out.actions[:, None]

    return ChunkExecutor(
        chunks,
        chunk_size=model.chunk_size,
        history=model.history,
        execution=execution or default_execution(policy.spec.options),
    )


MODE_FLOOR = 0.1
"""A tracked mixture component is left once its weight falls below this (its mode has
ended, e.g. the demonstrations stop doing that); then the most likely one is taken."""


class ModeTracker:
    """A mixture policy (``gmm``) in rollouts: each episode starts with the most likely
    component's mean and then stays with the component nearest (in standardised units) its
    previous action while that one's weight is at least ``MODE_FLOOR``. Re-choosing the most
    likely component every step lets an episode flip between two demonstrated ways of acting
    where their weights are close, and the flips average them out."""

    def __init__(self, model: Any, goal_dims: Any) -> None:
        self.model = model
        self.goal_dims = torch.tensor(list(goal_dims), dtype=torch.int64)
        self._previous: dict[int, torch.Tensor] = {}  # episode -> its last (A,) standardised action

    def act_episodes(self, observations: np.ndarray, episode_ids: np.ndarray) -> np.ndarray:
        """(n, obs_dim) current observations of episodes ``episode_ids`` (n,) -> (n, A) actions."""
        obs = torch.from_numpy(np.ascontiguousarray(observations, dtype=np.float32))
        goals = obs.index_select(1, self.goal_dims) if len(self.goal_dims) else None
        with torch.inference_mode():
            weights, means, _ = self.model.components(obs, goals)  # (n, N), (n, N, A)
            pick = weights.argmax(dim=1)  # (n,)
            ids = [int(i) for i in episode_ids]
            for k, episode in enumerate(ids):
                previous = self._previous.get(episode)
                if previous is None:
                    continue
                nearest = int((means[k] - previous).square().sum(dim=1).argmin())
                if weights[k, nearest] >= MODE_FLOOR:
                    pick[k] = nearest
            chosen = means[torch.arange(len(ids)), pick]  # (n, A)
            for k, episode in enumerate(ids):
                self._previous[episode] = chosen[k].clone()
            return self.model.normalizer.to_env(chosen).numpy()


class _FrameActor:
    """A single-step policy with cameras: acts on each vector step's states and frames."""

    def __init__(self, predict: Any) -> None:
        self._predict = predict

    def act_observed(self, observed: Observed) -> np.ndarray:
        return self._predict(observed.observations, images=observed.images).actions  # type: ignore[no-any-return]


def _frames(frames: dict[str, np.ndarray], cameras: dict[str, tuple[int, ...]]) -> dict[str, torch.Tensor]:
    """The policy's cameras' frames (B, [history,] H, W, C) as uint8 tensors; ValueError naming
    a camera the env lacks or whose frames are not the size the policy was trained on."""
    missing = [cam for cam in cameras if cam not in frames]
    if missing:
        have = ", ".join(frames) or "none"
        raise ValueError(f"images: missing camera {missing[0]!r} (the env has: {have})")
    for cam, shape in cameras.items():
        if tuple(frames[cam].shape[-3:]) != tuple(shape):
            got = tuple(frames[cam].shape[-3:])
            raise ValueError(f"images.{cam}: the env's frames are {got}, the policy expects {tuple(shape)}")
    return {cam: torch.from_numpy(np.ascontiguousarray(frames[cam], dtype=np.uint8)) for cam in cameras}
