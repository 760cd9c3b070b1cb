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

A pixel env (``learning.envs.pixels``) is rolled out the same way: each vector step shows
the policy an ``Observed`` (``learning.envs.observed``) with the state rows, every camera's
frames and the privileged full observation, which experts act on and success rules read.
A plain act function gets the state rows only. ``collect`` keeps the frames
(``Demonstrations.images``); an evaluation keeps only each env's current one.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from learning.data.demonstrations import ActionSpec, Demonstrations
from learning.data.frames import FrameFile
from learning.envs.experts import Expert
from learning.envs.observed import Observed
from learning.envs.pixels import PRIVILEGED
from learning.envs.registry import SUCCESS_RULES, action_spec, check_env_id, make_env

ActFn = Callable[[np.ndarray], np.ndarray]
"""Batched policy: observations (B, obs_dim) float32 -> (B,) int or (B, act_dim) float."""
ProgressFn = Callable[[float], None]
"""Called with the fraction of episodes finished, after each episode."""
StepPolicy = Callable[[Observed], np.ndarray]
"""What the rollout loop calls: one vector step's ``Observed`` -> actions."""


def episode_policy(act: Any) -> StepPolicy:
    """``act.act_observed`` where it has one (an expert, an actor that takes frames), else
    ``act.act_episodes(observations, episode_ids)`` for a policy that keeps per-episode
    state (a demonstrator, a chunk executor), else ``act`` called with the states only."""
    act_observed = getattr(act, "act_observed", None)
    if act_observed is not None:
        return act_observed  # type: ignore[no-any-return]
    act_episodes = getattr(act, "act_episodes", None)
    if act_episodes is not None:
        return lambda observed: act_episodes(observed.observations, observed.episode_ids)
    return lambda observed: act(observed.observations)


@dataclass(frozen=True)
class Episode:
    """One finished episode's transitions."""

    index: int
    observations: np.ndarray
    """(L, obs_dim) float32: the states (a pixel env's state part)."""
    actions: np.ndarray
    """(L,) int64 or (L, act_dim) float32: what the env was given (clipped to the box), or
    under collection noise (``demonstration_noise``) the demonstrator's clean actions."""
    rewards: np.ndarray
    """(L,) float64."""
    next_observations: np.ndarray
    """(L, obs_dim) float32."""
    terminated: bool
    truncated: bool
    info: dict
    """The last step's info."""
    images: dict[str, np.ndarray] = field(default_factory=dict)
    """Camera -> (L, H, W, C) uint8 frames of the ``observations`` rows (kept by ``collect``)."""
    privileged_observations: np.ndarray | None = None
    """(L, P) float32: a pixel env's full observations of those rows; None for a state env."""
    privileged_next_observations: np.ndarray | None = None
    """(L, P) float32, likewise."""

    @property
    def full_observations(self) -> np.ndarray:
        """The env's full observations: the privileged ones of a pixel env."""
        return self.observations if self.privileged_observations is None else self.privileged_observations

    @property
    def full_next_observations(self) -> np.ndarray:
        if self.privileged_next_observations is None:
            return self.next_observations
        return self.privileged_next_observations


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
    result does not depend on ``num_envs`` either. A pixel env renders no frames for it.
    """
    check_env_id(env_id)
    spec = action_spec(env_id)
    generators: dict[int, np.random.Generator] = {}

    def policy(observed: Observed) -> np.ndarray:
        ids = observed.episode_ids
        for i in ids:
            if i not in generators:
                generators[i] = np.random.default_rng([seed, int(i)])
        return np.stack([_uniform_action(generators[i], spec) for i in ids])

    return _score(policy, env_id, episodes, seed, max_steps, num_envs, None, frames=False)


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
    frames_dir: str | Path | None = None,
) -> Demonstrations:
    """Demonstrations of ``expert_or_act`` on the seeds ``evaluate`` uses, with rewards
    (and a pixel env's frames, ``images``).

    An episodic demonstrator (``act_episodes``, ``learning.envs.demonstrators``) is used per episode.
    A demonstrator with a ``demonstration_noise`` (``learning.envs.experts.NoisyDemonstrations``)
    is collected the DART way: the env is given its action plus Gaussian noise of that std (episode
    ``i``'s from a generator seeded with ``seed + i``), the episode records the clean action.
    ``frames_dir`` stages a pixel env's frames in files there as the episodes finish, so
    memory holds about ``num_envs`` episodes of frames instead of all of them; ``images``
    are then read-only maps of unlinked files (``learning.data.frames.FrameFile``).
    """
    spec = action_spec(env_id)
    if frames_dir is None:
        found = collect_episodes(
            expert_or_act,
            env_id,
            episodes=episodes,
            seed=seed,
            max_steps=max_steps,
            num_envs=num_envs,
            on_progress=on_progress,
        )
        return demonstrations(found, spec)
    _check_positive(episodes=episodes)
    Path(frames_dir).mkdir(parents=True, exist_ok=True)
    with contextlib.ExitStack() as stack:
        staged = _StagedFrames(Path(frames_dir), stack)
        run_episodes(
            episode_policy(expert_or_act),
            env_id,
            episodes=episodes,
            seed=seed,
            max_steps=max_steps,
            num_envs=num_envs,
            on_episode=_with_progress(staged.add, episodes, on_progress),
            perturb=demonstration_noise(expert_or_act, spec, seed),
        )
        return demonstrations(staged.episodes, spec, images=staged.finish())


class _StagedFrames:
    """Finished episodes taken in index order, their frames appended to one file a camera."""

    def __init__(self, directory: Path, stack: contextlib.ExitStack) -> None:
        self.directory, self.stack = directory, stack
        self.episodes: list[Episode] = []
        """Taken so far, in index order, without their frames."""
        self._waiting: dict[int, Episode] = {}
        self._files: dict[str, FrameFile] = {}

    def add(self, episode: Episode) -> None:
        self._waiting[episode.index] = episode
        while len(self.episodes) in self._waiting:  # the next episode in index order is done
            taken = self._waiting.pop(len(self.episodes))
            for cam, frames in taken.images.items():  # (L, H, W, C)
                if cam not in self._files:
                    _, h, w, c = frames.shape
                    rows_as_appended = (-1, h, w, c)
                    staging = FrameFile(self.directory, f"images_{cam}", rows_as_appended)
                    self._files[cam] = self.stack.enter_context(staging)
                self._files[cam].append(frames)
            self.episodes.append(replace(taken, images={}))

    def finish(self) -> dict[str, np.ndarray]:
        """Camera -> (T, H, W, C) read-only frames of every episode taken."""
        return {cam: file.finish() for cam, file in self._files.items()}


def collect_episodes(
    act: Expert | ActFn | Any,
    env_id: str,
    *,
    episodes: int,
    seed: int = 0,
    max_steps: int | None = None,
    num_envs: int = 8,
    on_progress: ProgressFn | None = None,
) -> list[Episode]:
    """``collect``'s episodes, in index order, frames and privileged observations included."""
    _check_positive(episodes=episodes)
    finished: list[Episode | None] = [None] * episodes

    def keep(episode: Episode) -> None:
        finished[episode.index] = episode

    run_episodes(
        episode_policy(act),
        env_id,
        episodes=episodes,
        seed=seed,
        max_steps=max_steps,
        num_envs=num_envs,
        on_episode=_with_progress(keep, episodes, on_progress),
        perturb=demonstration_noise(act, action_spec(env_id), seed),
    )
    return [e for e in finished if e is not None]


Perturbation = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""(episode_ids (n,), actions (n, dim) float32) -> the actions the envs are given."""
NOISE_STREAM = 0xDA27
"""Mixed into the seeds of the collection noise generators (apart from other per-episode draws)."""


def demonstration_noise(demonstrator: Any, spec: ActionSpec, seed: int) -> Perturbation | None:
    """The perturbation of ``demonstrator``'s executed actions during collection (DART): Gaussian
    noise of its ``demonstration_noise`` std, clipped to the action box; None without one."""
    std = float(getattr(demonstrator, "demonstration_noise", 0.0) or 0.0)
    if std <= 0.0:
        return None
    if spec.type != "continuous":
        raise ValueError(f"demonstration_noise needs continuous actions, not {spec.type}")
    generators: dict[int, np.random.Generator] = {}

    def perturb(episode_ids: np.ndarray, actions: np.ndarray) -> np.ndarray:
        noise = np.empty_like(actions)
        for row, i in enumerate(episode_ids.tolist()):
            if i not in generators:
                generators[i] = np.random.default_rng([NOISE_STREAM, seed + i])
            noise[row] = generators[i].normal(0.0, std, size=actions.shape[1:])
        return np.clip(actions + noise, spec.low, spec.high).astype(np.float32)

    return perturb


def run_episodes(
    policy: StepPolicy,
    env_id: str,
    *,
    episodes: int,
    seed: int,
    max_steps: int | None,
    num_envs: int,
    on_episode: Callable[[Episode], None],
    keep_images: bool = True,
    frames: bool = True,
    perturb: Perturbation | None = None,
) -> None:
    """The lock-step batch loop; calls ``on_episode`` as each episode finishes.

    ``keep_images`` False keeps only each env's current frames (the episodes come without);
    ``frames`` False renders none (black frames: for a policy that never looks at them);
    ``perturb`` changes the actions the envs are given, the episodes keep the policy's.
    """
    _check_positive(episodes=episodes, num_envs=num_envs)
    if max_steps is not None:
        _check_positive(max_steps=max_steps)
    spec = action_spec(env_id)
    envs = [make_env(env_id, max_steps=max_steps) for _ in range(min(num_envs, episodes))]
    for env in envs if not frames else ():
        env.set_wrapper_attr("blind", True, force=False)  # a pixel env's (learning.envs.pixels)
    try:
        running = [_Running.start(env, i, seed, keep_images) for i, env in enumerate(envs)]
        next_index = len(running)
        while running:
            observed = _observed(running)
            actions = _env_actions(policy(observed), len(running), spec)
            executed = actions if perturb is None else perturb(observed.episode_ids, actions)
            # Python ints pass Discrete.contains' fast path; Box actions stay (dim,) arrays
            per_env = actions.tolist() if spec.type == "discrete" else list(actions)
            given = per_env if perturb is None else list(executed)
            still_running = []
            for run, action, label in zip(running, given, per_env, strict=True):
                episode = run.step(action, label)
                if episode is None:
                    still_running.append(run)
                    continue
                on_episode(episode)
                if next_index < episodes:
                    still_running.append(_Running.start(run.env, next_index, seed, keep_images))
                    next_index += 1
            running = still_running
    finally:
        for env in envs:
            env.close()


def _observed(running: list[_Running]) -> Observed:
    """This vector step's rows of every running episode."""
    first = running[0]
    return Observed(
        observations=np.stack([r.states[-1] for r in running]),  # (n, obs_dim) float32
        episode_ids=np.array([r.index for r in running], dtype=np.int64),  # (n,)
        images={cam: np.stack([r.frames[cam][-1] for r in running]) for cam in first.frames},  # (n, H, W, C)
        privileged=None if first.privileged is None else np.stack([r.privileged[-1] for r in running]),  # type: ignore[index]
    )


@dataclass
class _Running:
    """One env's episode in progress (mutable: it grows every step)."""

    env: gym.Env
    index: int
    keep_images: bool
    states: list[np.ndarray] = field(default_factory=list)
    """L + 1 observations (obs_dim,) float32 so far (a pixel env's states)."""
    privileged: list[np.ndarray] | None = None
    """A pixel env's L + 1 full observations (P,) float32; None for a state env."""
    frames: dict[str, list[np.ndarray]] = field(default_factory=dict)
    """Camera -> the L + 1 frames (H, W, C) uint8 so far, or the last one only (not ``keep_images``)."""
    actions: list[Any] = field(default_factory=list)
    """Python ints (discrete) or (act_dim,) float32 arrays."""
    rewards: list[float] = field(default_factory=list)

    @classmethod
    def start(cls, env: gym.Env, index: int, seed: int, keep_images: bool) -> _Running:
        run = cls(env, index, keep_images)
        run._observe(*env.reset(seed=seed + index))
        return run

    def _observe(self, obs: Any, info: dict) -> None:
        if not isinstance(obs, dict):
            self.states.append(np.asarray(obs, dtype=np.float32).ravel())
            return
        self.states.append(np.asarray(obs["state"], dtype=np.float32).ravel())
        if self.privileged is None:
            self.privileged = []
        self.privileged.append(np.asarray(info[PRIVILEGED], dtype=np.float32).ravel())
        for cam, frame in obs["images"].items():
            frames = self.frames.setdefault(cam, [])
            if not self.keep_images:
                frames.clear()
            frames.append(frame)

    def step(self, action: int | np.ndarray, label: int | np.ndarray) -> Episode | None:
        """Step the env with ``action``, record ``label`` (the same but under collection
        noise); the finished ``Episode`` when this step ended it, else None."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._observe(obs, info)
        self.actions.append(label)
        self.rewards.append(float(reward))
        if not (terminated or truncated):
            return None
        trace = np.stack(self.states)  # (L + 1, obs_dim)
        full = None if self.privileged is None else np.stack(self.privileged)  # (L + 1, P)
        return Episode(
            index=self.index,
            observations=trace[:-1],
            actions=np.asarray(self.actions),  # (L,) int64 or (L, act_dim) float32
            rewards=np.asarray(self.rewards, dtype=np.float64),
            next_observations=trace[1:],
            terminated=bool(terminated),
            truncated=bool(truncated),
            info=dict(info),
            images={cam: np.stack(f[:-1]) for cam, f in self.frames.items()} if self.keep_images else {},
            privileged_observations=None if full is None else full[:-1],
            privileged_next_observations=None if full is None else full[1:],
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
    return rule.decide(episode.full_next_observations, episode.terminated, episode.truncated)


def _score(
    policy: StepPolicy,
    env_id: str,
    episodes: int,
    seed: int,
    max_steps: int | None,
    num_envs: int,
    on_progress: ProgressFn | None,
    frames: bool = True,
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
        keep_images=False,
        frames=frames,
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


def demonstrations(
    episodes: list[Episode], spec: ActionSpec, images: dict[str, np.ndarray] | None = None
) -> Demonstrations:
    """Finished episodes (in index order) as one dataset, with their frames or ``images``."""
    lengths = [len(e.rewards) for e in episodes]
    ends = np.cumsum(lengths) - 1  # (E,) last row of each episode
    terminals = np.zeros(sum(lengths), dtype=bool)
    truncations = np.zeros(sum(lengths), dtype=bool)
    terminals[ends] = [e.terminated for e in episodes]
    truncations[ends] = [e.truncated and not e.terminated for e in episodes]
    actions = np.concatenate([e.actions for e in episodes])
    if images is None:
        images = {cam: np.concatenate([e.images[cam] for e in episodes]) for cam in episodes[0].images}
    return Demonstrations(
        observations=np.concatenate([e.observations for e in episodes]),  # (T, obs_dim)
        actions=actions.astype(np.int64 if spec.type == "discrete" else np.float32),
        episode_ids=np.repeat(np.arange(len(episodes), dtype=np.int64), lengths),  # (T,)
        rewards=np.concatenate([e.rewards for e in episodes]).astype(np.float32),
        terminals=terminals,
        truncations=truncations,
        next_observations=np.concatenate([e.next_observations for e in episodes]),
        action_spec=spec,
        images=images,  # camera -> (T, H, W, C)
    )


def _check_positive(**values: int) -> None:
    for name, value in values.items():
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
