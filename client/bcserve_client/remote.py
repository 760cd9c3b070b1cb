"""RemotePolicy: a served policy as a callable for Gymnasium loops."""

from __future__ import annotations

from collections import deque
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from bcserve_client.client import Client
    from bcserve_client.types import Prediction


class RemotePolicy:
    """``action = policy(observation)`` against ``/v1/predict``.

    One observation ``(obs_dim,)`` gives one action; a batch ``(B, obs_dim)`` (a vector env)
    gives ``(B, …)`` actions from one request. When the server answers with
    ``action_chunks`` (chunked families), the chunk is executed step by step (receding
    horizon: ``execute_steps`` of it, default the policy's ``execute_steps`` or the whole
    chunk) before the server is asked again. Policies that take a ``history`` of past
    observations get the last ones this object has seen (the first observation repeated at
    the start), camera frames included. Call ``reset()`` when an episode starts again.

    Camera policies: pass ``images={camera: frames}`` ((H, W, C) uint8 for one observation,
    (B, H, W, C) for a batch), or the pixel environments' observation itself,
    ``{"state": ..., "images": {camera: ...}}``.
    """

    def __init__(self, client: Client, name: str, version: int | str | None = None, *,
                 execute_steps: int | None = None, history: int | None = None) -> None:
        self.client, self.name, self.version = client, name, version
        self.execute_steps, self.history = execute_steps, history
        self.last: Prediction | None = None
        """The server's last answer (version served, uncertainty)."""
        self.requests = 0
        self._plan: deque[np.ndarray] = deque()
        self._past: deque[np.ndarray] = deque()
        self._past_frames: deque[dict[str, np.ndarray]] = deque()

    def reset(self) -> None:
        """Forget the queued chunk and the observation history (a new episode)."""
        self._plan.clear()
        self._past.clear()
        self._past_frames.clear()

    def _defaults(self) -> None:
        """``history`` and ``execute_steps`` from the served version's config, once."""
        if self.history is not None and self.execute_steps is not None:
            return
        config: dict[str, Any] = self.client.policies.version(self.name, self._version()).config
        if self.history is None:
            self.history = int(config.get("history") or 0)
        if self.execute_steps is None:
            self.execute_steps = int(config.get("execute_steps") or 0) or None

    def _version(self) -> int | str:
        if self.version is not None:
            return self.version
        policy = self.client.policies.get(self.name)
        return policy.aliases.get("production") or policy.latest_version or 1

    def __call__(self, observation: Any, goal: Any = None, images: dict[str, Any] | None = None) -> Any:
        if isinstance(observation, dict):  # a pixel environment's {"state", "images"}
            images = observation.get("images") if images is None else images
            observation = observation.get("state", ())
        obs = np.asarray(observation, dtype=np.float32)
        single = obs.ndim <= 1
        batch = obs.reshape(1, -1) if single else obs  # (B, obs_dim); obs_dim may be 0
        frames = {cam: np.asarray(f, dtype=np.uint8)[None] if single else np.asarray(f, dtype=np.uint8)
                  for cam, f in (images or {}).items()}  # each (B, H, W, C)
        if self.history is None:
            self._defaults()
        if self._plan and self._plan[0].shape[0] != batch.shape[0]:
            self._plan.clear()  # the batch changed size: the queued chunk is not for it
        if not self._plan:
            self._ask(batch, goal, frames)
        self._remember(batch, frames)
        actions = self._plan.popleft()
        return actions[0] if single else actions

    def _ask(self, batch: np.ndarray, goal: Any, frames: dict[str, np.ndarray]) -> None:
        goals = None if goal is None else np.asarray(goal, dtype=np.float32).reshape(len(batch), -1)
        history = self._history_for(batch) if self.history else None
        past = self._frame_history_for(frames) if self.history and frames else None
        self.last = self.client.policies.predict(self.name, batch, version=self.version, goals=goals,
                                                 history=history, images=frames or None, image_history=past)
        self.requests += 1
        chunks = self.last.action_chunks
        if chunks is None:
            self._plan.append(self.last.actions)
            return
        steps = chunks.shape[1] if not self.execute_steps else min(self.execute_steps, chunks.shape[1])
        self._plan.extend(chunks[:, t] for t in range(steps))  # each (B, act_dim)

    def _history_for(self, batch: np.ndarray) -> np.ndarray:
        past = list(self._past)[-int(self.history or 0):]
        if not past or past[0].shape != batch.shape:
            past = []
        pad = [past[0] if past else batch] * (int(self.history or 0) - len(past))
        return np.stack(pad + past, axis=1)  # (B, history, obs_dim)

    def _frame_history_for(self, frames: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        steps = int(self.history or 0)
        past = list(self._past_frames)[-steps:]
        if past and any(past[0].get(c) is None or past[0][c].shape != f.shape for c, f in frames.items()):
            past = []
        pad = [past[0] if past else frames] * (steps - len(past))
        return {cam: np.stack([p[cam] for p in pad + past], axis=1) for cam in frames}  # (B, T, H, W, C)

    def _remember(self, batch: np.ndarray, frames: dict[str, np.ndarray]) -> None:
        if self.history:
            self._past.append(batch.copy())
            while len(self._past) > self.history:
                self._past.popleft()
            if frames:
                self._past_frames.append({cam: f.copy() for cam, f in frames.items()})
                while len(self._past_frames) > self.history:
                    self._past_frames.popleft()
