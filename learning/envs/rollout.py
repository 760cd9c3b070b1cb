"""Evaluation rollouts, random baselines and expert demonstration collection.

Episodes run in a lock-step batch of ``num_envs`` environments in this process: each
vector step calls the policy once with the observations of every env whose episode is
still running, then steps those envs. Gymnasium's ``SyncVectorEnv`` is the same Python
loop, but its autoreset cannot give each new episode its own seed and it must step
every sub-env, so the tail of an evaluation would run (and ask the policy about)
finished envs. ``AsyncVectorEnv`` pays a process hop per step, which on the 2 shared
cores a worker gets costs more than these envs' physics.

Episode ``i`` always resets with seed ``seed + i``; results are stored by episode index,
so the same seed gives the same result whatever ``num_envs`` is (for a policy whose
rows do not depend on the rest of the batch).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from learning.data.demonstrations import ActionSpec, Demonstrations
from learning.envs.experts import Expert
from learning.envs.registry import SUCCESS_RULES, action_spec, check_env_id, make_env

ActFn = Callable[[np.ndarray], np.ndarray]
"""Batched policy: observations (B, obs_dim) float32 -> (B,) int or (B, act_dim) float."""
ProgressFn = Callable[[float], None]
"""Called with the fraction of episodes finished, after each episode."""
_EpisodePolicy = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""(observations (n, obs_dim), episode indices (n,)) -> actions."""


def episode_policy(act: Any) -> _EpisodePolicy:
    """``act.act_episodes`` for a policy that keeps per-episode state (a demonstrator, a
    chunk executor), else ``act`` called with the observations only."""
    act_episodes = getattr(act, "act_episodes", None)
    if act_episodes is not None:
        return act_episodes  # type: ignore[no-any-return]
    return lambda obs, _ids: act(obs)


@dataclass(frozen=True)
class Episode:
    """One finished episode's transitions."""

    index: int
    observations: np.ndarray
    """(L, obs_dim) float32."""
    actions: np.ndarray
    """(L,) int64 or (L, act_dim) float32: what the env was given (clipped to the box)."""
    rewards: np.ndarray
    """(L,) float64."""
    next_observations: np.ndarray
    """(L, obs_dim) float32."""
    terminated: bool
    truncated: bool
    info: dict
    """The last step's info."""


@dataclass(frozen=True)
class EvalResult:
    """Per-episode outcomes, in episode order, and their summary."""

    returns: list[float]
    lengths: list[int]
    successes: list[bool] | None
    """None where the env has no success signal or rule."""

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std_return(self) -> float:
        """Population standard deviation (ddof=0), as stable-baselines3 reports it."""
        return float(np.std(self.returns))

    @property
    def min_return(self) -> float:
        return float(np.min(self.returns))

    @property
    def max_return(self) -> float:
        return float(np.max(self.returns))

    @property
    def mean_length(self) -> float:
        return float(np.mean(self.lengths))

    @property
    def success_rate(self) -> float | None:
        return None if self.successes is None else float(np.mean(self.successes))

    def to_dict(self) -> dict:
        return {
            "mean_return": self.mean_return,
            "std_return": self.std_return,
            "min_return": self.min_return,
            "max_return": self.max_return,
            "mean_length": self.mean_length,
            "success_rate": self.success_rate,
            "returns": list(self.returns),
            "lengths": list(self.lengths),
            "successes": None if self.successes is None else list(self.successes),
        }


def evaluate(
    act: ActFn | Any,
    env_id: str,
    *,
    episodes: int,
    seed: int = 0,
    max_steps: int | None = None,
    num_envs: int = 8,
    on_progress: ProgressFn | None = None,
) -> EvalResult:
    """Roll ``act`` out for ``episodes`` episodes; episode i resets with seed ``seed + i``.

    ``max_steps`` caps each episode (a truncation); it never extends the env's time limit.
    ``act`` may instead have ``act_episodes(observations, episode_ids)`` (``episode_policy``).
    """
    return _score(episode_policy(act), env_id, episodes, seed, max_steps, num_envs, on_progress)


def random_baseline(
    env_id: str,
    *,
    episodes: int,
    seed: int = 0,
    max_steps: int | None = None,
    num_envs: int = 8,
) -> EvalResult:
    """A uniform random policy on the same reset seeds as ``evaluate``.

    Episode i draws its actions from its own generator seeded with (seed, i), so the
    result does not depend on ``num_envs`` either.
    """
    check_env_id(env_id)
    spec = action_spec(env_id)
    generators: dict[int, np.random.Generator] = {}

    def policy(obs: np.ndarray, ids: np.ndarray) -> np.ndarray:
        for i in ids:
            if i not in generators:
                generators[i] = np.random.default_rng([seed, int(i)])
        return np.stack([_uniform_action(generators[i], spec) for i in ids])

    return _score(policy, env_id, episodes, seed, max_steps, num_envs, None)


def normalized_score(policy_return: float, random_return: float, expert_return: float) -> float | None:
    """(policy - random) / (expert - random): 0 is random, 1 is expert; None if they tie."""
    if expert_return == random_return:
        return None
    return (policy_return - random_return) / (expert_return - random_return)


def collect(
    expert_or_act: Expert | ActFn | Any,
    env_id: str,
    *,
    episodes: int,
    seed: int = 0,
    max_steps: int | None = None,
    num_envs: int = 8,
    on_progress: ProgressFn | None = None,
) -> Demonstrations:
    """Demonstrations of ``expert_or_act`` on the seeds ``evaluate`` uses, with rewards.

    An episodic demonstrator (``act_episodes``, ``learning.envs.demonstrators``) is used per episode.
    """
    _check_positive(episodes=episodes)
    finished: list[Episode | None] = [None] * episodes

    def keep(episode: Episode) -> None:
        finished[episode.index] = episode

    run_episodes(
        episode_policy(expert_or_act),  # an Expert is a batched act function too
        env_id,
        episodes=episodes,
        seed=seed,
        max_steps=max_steps,
        num_envs=num_envs,
        on_episode=_with_progress(keep, episodes, on_progress),
    )
    return _demonstrations([e for e in finished if e is not None], action_spec(env_id))


def run_episodes(
    policy: _EpisodePolicy,
    env_id: str,
    *,
    episodes: int,
    seed: int,
    max_steps: int | None,
    num_envs: int,
    on_episode: Callable[[Episode], None],
) -> None:
    """The lock-step batch loop; calls ``on_episode`` as each episode finishes."""
    _check_positive(episodes=episodes, num_envs=num_envs)
    if max_steps is not None:
        _check_positive(max_steps=max_steps)
    spec = action_spec(env_id)
    envs = [make_env(env_id, max_steps=max_steps) for _ in range(min(num_envs, episodes))]
    try:
        running = [_Running.start(env, i, seed) for i, env in enumerate(envs)]
        next_index = len(running)
        while running:
            obs = np.stack([r.states[-1] for r in running])  # (n, obs_dim) float32
            ids = np.array([r.index for r in running], dtype=np.int64)  # (n,)
            actions = _env_actions(policy(obs, ids), len(running), spec)
            # Python ints pass Discrete.contains' fast path; Box actions stay (dim,) arrays
            per_env = actions.tolist() if spec.type == "discrete" else list(actions)
            still_running = []
            for run, action in zip(running, per_env, strict=True):
                episode = run.step(action)
                if episode is None:
                    still_running.append(run)
                    continue
                on_episode(episode)
                if next_index < episodes:
                    still_running.append(_Running.start(run.env, next_index, seed))
                    next_index += 1
            running = still_running
    finally:
        for env in envs:
            env.close()


@dataclass
class _Running:
    """One env's episode in progress (mutable: it grows every step)."""

    env: gym.Env
    index: int
    states: list[np.ndarray]
    """L + 1 observations (obs_dim,) float32 so far."""
    actions: list[Any] = field(default_factory=list)
    """Python ints (discrete) or (act_dim,) float32 arrays."""
    rewards: list[float] = field(default_factory=list)

    @classmethod
    def start(cls, env: gym.Env, index: int, seed: int) -> _Running:
        obs, _info = env.reset(seed=seed + index)
        return cls(env, index, [np.asarray(obs, dtype=np.float32).ravel()])

    def step(self, action: int | np.ndarray) -> Episode | None:
        """Step the env; the finished ``Episode`` when this step ended it, else None."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.states.append(np.asarray(obs, dtype=np.float32).ravel())
        self.actions.append(action)
        self.rewards.append(float(reward))
        if not (terminated or truncated):
            return None
        trace = np.stack(self.states)  # (L + 1, obs_dim)
        return Episode(
            index=self.index,
            observations=trace[:-1],
            actions=np.asarray(self.actions),  # (L,) int64 or (L, act_dim) float32
            rewards=np.asarray(self.rewards, dtype=np.float64),
            next_observations=trace[1:],
            terminated=bool(terminated),
            truncated=bool(truncated),
            info=dict(info),
        )


def _env_actions(raw: np.ndarray, n: int, spec: ActionSpec) -> np.ndarray:
    """Validate a policy's batch of actions; (n,) int64 or (n, dim) float32 in the box."""
    actions = np.asarray(raw)
    if spec.type == "discrete":
        if actions.size != n or actions.ndim not in (1, 2):
            raise ValueError(f"policy returned actions of shape {actions.shape}, expected ({n},)")
        actions = actions.reshape(n)
        if not np.issubdtype(actions.dtype, np.integer):
            if not np.all(np.isfinite(actions)) or np.any(actions != np.round(actions)):
                raise ValueError("policy returned non-integer actions for a discrete env")
        ids = actions.astype(np.int64)
        assert spec.num_actions is not None
        if ids.min() < 0 or ids.max() >= spec.num_actions:
            raise ValueError(f"policy returned action ids outside 0..{spec.num_actions - 1}")
        return ids
    if actions.size != n * spec.dim or actions.ndim not in (1, 2):
        raise ValueError(f"policy returned actions of shape {actions.shape}, expected ({n}, {spec.dim})")
    actions = actions.astype(np.float32).reshape(n, spec.dim)
    if not np.all(np.isfinite(actions)):
        raise ValueError("policy returned NaN or infinite actions")
    return np.clip(actions, spec.low, spec.high).astype(np.float32)


def _uniform_action(rng: np.random.Generator, spec: ActionSpec) -> np.ndarray:
    if spec.type == "discrete":
        assert spec.num_actions is not None
        return np.asarray(rng.integers(spec.num_actions), dtype=np.int64)
    assert spec.low is not None and spec.high is not None
    return rng.uniform(spec.low, spec.high).astype(np.float32)  # (dim,)


def _success(episode: Episode, env_id: str) -> bool | None:
    """The env's ``info["is_success"]`` if given, else its documented rule, else None."""
    if "is_success" in episode.info:
        return bool(episode.info["is_success"])
    rule = SUCCESS_RULES.get(env_id)
    if rule is None:
        return None
    return rule.decide(episode.next_observations, episode.terminated, episode.truncated)


def _score(
    policy: _EpisodePolicy,
    env_id: str,
    episodes: int,
    seed: int,
    max_steps: int | None,
    num_envs: int,
    on_progress: ProgressFn | None,
) -> EvalResult:
    _check_positive(episodes=episodes)
    returns = [math.nan] * episodes
    lengths = [0] * episodes
    successes: list[bool | None] = [None] * episodes

    def score(episode: Episode) -> None:
        returns[episode.index] = float(episode.rewards.sum())
        lengths[episode.index] = len(episode.rewards)
        successes[episode.index] = _success(episode, env_id)

    run_episodes(
        policy,
        env_id,
        episodes=episodes,
        seed=seed,
        max_steps=max_steps,
        num_envs=num_envs,
        on_episode=_with_progress(score, episodes, on_progress),
    )
    verdicts = [s for s in successes if s is not None]
    return EvalResult(returns, lengths, verdicts if len(verdicts) == episodes else None)


def _with_progress(
    on_episode: Callable[[Episode], None], episodes: int, on_progress: ProgressFn | None
) -> Callable[[Episode], None]:
    done = 0

    def handle(episode: Episode) -> None:
        nonlocal done
        on_episode(episode)
        done += 1
        if on_progress is not None:
            on_progress(done / episodes)

    return handle


def _demonstrations(episodes: list[Episode], spec: ActionSpec) -> Demonstrations:
    lengths = [len(e.rewards) for e in episodes]
    ends = np.cumsum(lengths) - 1  # (E,) last row of each episode
    terminals = np.zeros(sum(lengths), dtype=bool)
    truncations = np.zeros(sum(lengths), dtype=bool)
    terminals[ends] = [e.terminated for e in episodes]
    truncations[ends] = [e.truncated and not e.terminated for e in episodes]
    actions = np.concatenate([e.actions for e in episodes])
    return Demonstrations(
        observations=np.concatenate([e.observations for e in episodes]),  # (T, obs_dim)
        actions=actions.astype(np.int64 if spec.type == "discrete" else np.float32),
        episode_ids=np.repeat(np.arange(len(episodes), dtype=np.int64), lengths),  # (T,)
        rewards=np.concatenate([e.rewards for e in episodes]).astype(np.float32),
        terminals=terminals,
        truncations=truncations,
        next_observations=np.concatenate([e.next_observations for e in episodes]),
        action_spec=spec,
    )


def _check_positive(**values: int) -> None:
    for name, value in values.items():
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
