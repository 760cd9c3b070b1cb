"""Human-like demonstrators built from the experts: the data plain MSE cloning gets wrong.

People who demonstrate a task are not a deterministic controller. Two habits break a
single-step MSE policy, and these demonstrators reproduce them with the built-in experts:

- ``BimodalReacher``: each episode picks one of Reacher's two inverse-kinematics solutions
  (elbow up or elbow down) by a coin flip and keeps it. From the start state the two pull
  the elbow in opposite directions, so the mean action keeps the arm straight.
- ``Pausing``: waits a random number of steps before starting and, while moving, stops
  and holds still for random stretches (as teleoperators do), so the same resting state
  is followed by "hold" in one episode and "move" in another.

They act per episode, so they implement ``act_episodes(observations, episode_ids)``
(``learning.envs.rollout`` passes the ids). Episode ``i``'s choices come from a generator
seeded with ``(seed, i)``: the same episodes are demonstrated whatever the batching. Like
the experts they act on the env's full observation, so in a pixel env
(``bcserve/ReacherPixels-v0``) they read the privileged one (``act_observed``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from learning.envs.experts import Expert, ReacherIK, get_expert
from learning.envs.observed import Observed


class BimodalReacher:
    """Reacher-v5 demonstrator that commits to elbow up or elbow down per episode."""

    env_id = "Reacher-v5"

    def __init__(self, seed: int = 0) -> None:
        base = get_expert(self.env_id)
        assert isinstance(base, ReacherIK)
        self.seed = seed
        self.branches = (dataclasses.replace(base, branch="up"), dataclasses.replace(base, branch="down"))

    def elbow_up(self, episode: int) -> bool:
        """Episode ``episode``'s coin flip."""
        return bool(np.random.default_rng([self.seed, episode]).random() < 0.5)

    def act_episodes(self, observations: np.ndarray, episode_ids: np.ndarray) -> np.ndarray:
        """(B, 10) observations of episodes ``episode_ids`` (B,) -> (B, 2) float32 torques."""
        up = np.array([self.elbow_up(int(i)) for i in episode_ids], dtype=bool)  # (B,)
        actions = np.empty((len(observations), 2), dtype=np.float32)
        for branch, rows in zip(self.branches, (up, ~up), strict=True):
            if rows.any():
                actions[rows] = branch.act(observations[rows])
        return actions

    def act_observed(self, observed: Observed) -> np.ndarray:
        """``act_episodes`` on the env's full observation (a pixel env's privileged one)."""
        return self.act_episodes(observed.full, observed.episode_ids)


def reacher_hold(observations: np.ndarray) -> np.ndarray:
    """Brake to a stop and stay there: joint damping only, (B, 10) -> (B, 2) float32."""
    return np.clip(-0.05 * observations[:, 6:8], -1.0, 1.0).astype(np.float32)


@dataclass
class _PauseSchedule:
    """One episode's plan: which of its steps the demonstrator holds still."""

    holds: np.ndarray
    """(max_steps,) bool."""
    step: int = 0


@dataclass
class Pausing:
    """Wraps an expert with hesitations; one object per collection (it counts steps).

    Episode ``i`` waits ``U{0..max_initial_wait}`` steps, then moves; with probability
    ``pause_probability`` it stops once more, ``U(pause_after)`` moving steps later, for
    ``U(pause_length)`` steps. While waiting or holding it outputs ``hold(observations)``.
    """

    expert: Expert | Callable[[np.ndarray], np.ndarray]
    hold: Callable[[np.ndarray], np.ndarray]
    seed: int = 0
    max_initial_wait: int = 6
    pause_probability: float = 0.7
    pause_after: tuple[int, int] = (3, 8)
    """Range (inclusive) of moving steps before the pause starts."""
    pause_length: tuple[int, int] = (3, 8)
    """Range (inclusive) of the pause's length in steps."""
    horizon: int = 1000
    _episodes: dict[int, _PauseSchedule] = field(default_factory=dict, repr=False)

    @property
    def env_id(self) -> str:
        return str(getattr(self.expert, "env_id", ""))

    def schedule(self, episode: int) -> np.ndarray:
        """(horizon,) bool: the steps of episode ``episode`` spent holding still."""
        rng = np.random.default_rng([self.seed, episode])
        holds = np.zeros(self.horizon, dtype=bool)
        wait = int(rng.integers(0, self.max_initial_wait + 1))
        holds[:wait] = True
        if rng.random() < self.pause_probability:
            start = wait + int(rng.integers(self.pause_after[0], self.pause_after[1] + 1))
            length = int(rng.integers(self.pause_length[0], self.pause_length[1] + 1))
            holds[start : start + length] = True
        return holds

    def act_episodes(self, observations: np.ndarray, episode_ids: np.ndarray) -> np.ndarray:
        """(B, obs_dim) observations of episodes ``episode_ids`` (B,) -> (B, act_dim) actions."""
        holding = np.empty(len(episode_ids), dtype=bool)
        for row, i in enumerate(episode_ids.tolist()):
            plan = self._episodes.get(i)
            if plan is None:
                plan = self._episodes[i] = _PauseSchedule(self.schedule(i))
            holding[row] = plan.holds[min(plan.step, self.horizon - 1)]
            plan.step += 1
        actions = np.asarray(self.expert(observations), dtype=np.float32).copy()
        if holding.any():
            actions[holding] = self.hold(observations[holding])
        return actions

    def act_observed(self, observed: Observed) -> np.ndarray:
        """``act_episodes`` on the env's full observation (a pixel env's privileged one)."""
        return self.act_episodes(observed.full, observed.episode_ids)


def pausing_reacher(seed: int = 0) -> Pausing:
    """The Reacher expert with hesitations: the pausing demonstration set."""
    return Pausing(get_expert("Reacher-v5"), reacher_hold, seed=seed)
