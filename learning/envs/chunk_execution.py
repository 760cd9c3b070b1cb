"""Executing action chunks in rollouts: receding horizon and ACT's temporal ensembling.

A chunked policy answers each observation with a chunk of C future actions. A rollout
can execute them two ways, the ways the papers do:

- receding horizon (Diffusion Policy): execute the first ``execute_steps`` actions of a
  chunk open-loop, then ask again;
- temporal ensembling (ACT): ask at every step and execute the weighted average of
  every chunk that covers this step, weight ``exp(-temporal_ensemble * i)`` with i = 0
  for the oldest chunk (so a larger weight favours older predictions, as in ACT).

``ChunkExecutor`` keeps that state per episode, and the observation history the policy
conditions on (the previous ``history`` observations, and camera frames, the first one
repeated before an episode's start, as in training). It has ``act_observed`` and
``act_episodes``, the episodic interfaces of ``learning.envs.rollout``, and asks the policy
once per vector step for every env that needs a new chunk.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from learning.envs.observed import Observed

ChunkFn = Callable[..., np.ndarray]
"""(observations (n, obs_dim), history (n, H, obs_dim) or None) -> chunks (n, C, act_dim);
with cameras also keywords ``images`` {cam: (n, h, w, c) uint8} and ``image_history``
{cam: (n, H, h, w, c) uint8} or None (H = 0)."""


@dataclass(frozen=True)
class Execution:
    """How a rollout executes chunks; ``temporal_ensemble`` set means ACT's ensembling."""

    execute_steps: int = field(default=1, metadata={"ge": 1})  # at most the chunk size: check
    """Receding horizon: actions of each chunk executed before re-planning (1..chunk size)."""
    temporal_ensemble: float | None = field(default=None, metadata={"ge": 0.0, "le": 10.0})
    """ACT's weight m in exp(-m * i); None uses the receding horizon instead."""

    def check(self, chunk_size: int) -> Execution:
        """Self, or ValueError naming the field that does not fit a policy of ``chunk_size``."""
        if isinstance(self.execute_steps, bool) or not isinstance(self.execute_steps, int):
            raise ValueError(f"execute_steps: must be an integer, got {self.execute_steps!r}")
        if not 1 <= self.execute_steps <= chunk_size:
            raise ValueError(
                f"execute_steps: must be in [1, {chunk_size}] (the chunk size), got {self.execute_steps}"
            )
        m = self.temporal_ensemble
        if m is not None and (isinstance(m, bool) or not isinstance(m, int | float) or not 0 <= m <= 10):
            raise ValueError(f"temporal_ensemble: must be a number in [0, 10] or null, got {m!r}")
        return self


@dataclass
class _EpisodeState:
    history: deque[np.ndarray]
    """The last H observations (obs_dim,), oldest first."""
    frames: dict[str, deque[np.ndarray]]
    """Camera -> its last H frames (h, w, c), oldest first."""
    queue: deque[np.ndarray] = field(default_factory=deque)
    """Receding horizon: the actions still to execute."""
    chunks: deque[tuple[int, np.ndarray]] = field(default_factory=deque)
    """Temporal ensembling: (step it was predicted at, (C, A) chunk) that still cover a step."""
    step: int = 0


class ChunkExecutor:
    """Per-episode chunk execution of a chunked policy (see the module docstring)."""

    def __init__(
        self, predict_chunks: ChunkFn, *, chunk_size: int, history: int, execution: Execution
    ) -> None:
        self.predict_chunks, self.chunk_size, self.history = predict_chunks, chunk_size, history
        self.execution = execution.check(chunk_size)
        self._episodes: dict[int, _EpisodeState] = {}
        self.policy_calls = 0

    def act_episodes(self, observations: np.ndarray, episode_ids: np.ndarray) -> np.ndarray:
        """(n, obs_dim) current observations of episodes ``episode_ids`` (n,) -> (n, A) actions."""
        return self.act_observed(Observed(observations, episode_ids))

    def act_observed(self, observed: Observed) -> np.ndarray:
        """The actions (n, A) for one vector step's states and frames (``Observed``)."""
        observations, images = observed.observations, observed.images
        states = [
            self._state(int(i), observations[k], {cam: f[k] for cam, f in images.items()})
            for k, i in enumerate(observed.episode_ids)
        ]
        ensembling = self.execution.temporal_ensemble is not None
        due = [k for k, s in enumerate(states) if ensembling or not s.queue]
        if due:
            history = None
            if self.history:
                history = np.stack([np.stack(states[k].history) for k in due])  # (d, H, obs_dim)
            frames: dict[str, dict[str, np.ndarray] | None] = {}
            if images:
                frames["images"] = {cam: f[due] for cam, f in images.items()}  # (d, h, w, c)
                frames["image_history"] = None
                if self.history:  # (d, H, h, w, c)
                    frames["image_history"] = {
                        cam: np.stack([np.stack(states[k].frames[cam]) for k in due]) for cam in images
                    }
            chunks = np.asarray(self.predict_chunks(observations[due], history, **frames), dtype=np.float32)
            self.policy_calls += 1
            for k, chunk in zip(due, chunks, strict=True):  # chunk: (C, A)
                if ensembling:
                    states[k].chunks.append((states[k].step, chunk))
                else:
                    states[k].queue.extend(chunk[: self.execution.execute_steps])
        actions = np.stack([self._next_action(s) for s in states])  # (n, A)
        for k, s in enumerate(states):
            if self.history:
                s.history.append(observations[k].copy())
                for cam, f in images.items():
                    s.frames[cam].append(f[k].copy())
            s.step += 1
        return actions

    def _state(self, episode: int, first_obs: np.ndarray, frames: dict[str, np.ndarray]) -> _EpisodeState:
        state = self._episodes.get(episode)
        if state is None:  # before the start, the history repeats the first observation and frames
            h = self.history
            state = _EpisodeState(
                deque([first_obs.copy()] * h, maxlen=h),
                {cam: deque([f.copy()] * h, maxlen=h) for cam, f in frames.items()},
            )
            self._episodes[episode] = state
        return state

    def _next_action(self, state: _EpisodeState) -> np.ndarray:
        if self.execution.temporal_ensemble is None:
            return state.queue.popleft()
        while state.chunks and state.step - state.chunks[0][0] >= self.chunk_size:
            state.chunks.popleft()  # no longer covers this step
        # (k, A): this step's action in every chunk that covers it, oldest chunk first
        covering = np.stack([chunk[state.step - start] for start, chunk in state.chunks])
        weights = np.exp(-self.execution.temporal_ensemble * np.arange(len(covering)))  # (k,)
        return (weights[:, None] * covering).sum(axis=0) / weights.sum()
