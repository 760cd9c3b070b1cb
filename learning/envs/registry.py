"""The Gymnasium / MuJoCo environments bcserve can roll out, their spaces and success rules."""

from __future__ import annotations

import contextlib
import copy
import functools
import logging
import math
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import gymnasium as gym
import mujoco
import numpy as np

from learning.data.demonstrations import ActionSpec
from learning.envs.pixels import PIXEL_TASKS

_log = logging.getLogger(__name__)

CANDIDATE_ENV_IDS: tuple[str, ...] = (
    "CartPole-v1",
    "Acrobot-v1",
    "MountainCar-v0",
    "MountainCarContinuous-v0",
    "Pendulum-v1",
    "InvertedPendulum-v5",
    "InvertedDoublePendulum-v5",
    "Reacher-v5",
    "Pusher-v5",
    "Swimmer-v5",
    "HalfCheetah-v5",
    "Hopper-v5",
    "Walker2d-v5",
    "Ant-v5",
    "Humanoid-v5",
    *PIXEL_TASKS,
)
"""Ids bcserve knows; only those that construct in this installation are supported (a pixel
env also needs its headless renderer to work: it renders at construction)."""


class UnknownEnvError(ValueError):
    """An environment id that is not supported here."""

    def __init__(self, env_id: str) -> None:
        self.env_id = env_id
        super().__init__(f"unsupported environment {env_id!r}; supported: {', '.join(supported_env_ids())}")


@dataclass(frozen=True)
class SuccessRule:
    """When an episode counts as a success, for envs whose info has no ``is_success``."""

    text: str
    """Human-readable statement of the rule (shown by ``GET /v1/envs``)."""
    decide: Callable[[np.ndarray, bool, bool], bool]
    """(next_observations (L, obs_dim), terminated, truncated) -> success. For a pixel env
    they are the underlying env's full observations (``learning.envs.pixels.PRIVILEGED``)."""


def _survived(next_obs: np.ndarray, terminated: bool, truncated: bool) -> bool:
    return truncated and not terminated


def _reached_goal(next_obs: np.ndarray, terminated: bool, truncated: bool) -> bool:
    return terminated


PENDULUM_UPRIGHT_RAD = 0.2
PENDULUM_FINAL_FRACTION = 0.1
REACHER_TOLERANCE = 0.02


def _pendulum_upright_at_end(next_obs: np.ndarray, terminated: bool, truncated: bool) -> bool:
    tail = max(1, math.ceil(PENDULUM_FINAL_FRACTION * len(next_obs)))
    angle = np.arctan2(next_obs[-tail:, 1], next_obs[-tail:, 0])  # (tail,)
    return bool(np.all(np.abs(angle) < PENDULUM_UPRIGHT_RAD))


def _reacher_on_target(next_obs: np.ndarray, terminated: bool, truncated: bool) -> bool:
    fingertip_to_target = next_obs[-1, 8:10]  # (2,) fingertip - target, xy
    return bool(np.linalg.norm(fingertip_to_target) < REACHER_TOLERANCE)


_SURVIVE = SuccessRule("survived to the time limit (truncated, never terminated)", _survived)
_GOAL = SuccessRule("reached the goal (the episode terminated)", _reached_goal)
SUCCESS_RULES: dict[str, SuccessRule] = {
    "CartPole-v1": _SURVIVE,
    "InvertedPendulum-v5": _SURVIVE,
    "InvertedDoublePendulum-v5": _SURVIVE,
    "MountainCar-v0": _GOAL,
    "MountainCarContinuous-v0": _GOAL,
    "Acrobot-v1": SuccessRule("swung the tip above the bar (the episode terminated)", _reached_goal),
    "Pendulum-v1": SuccessRule(
        f"|angle| < {PENDULUM_UPRIGHT_RAD} rad over the last "
        f"{PENDULUM_FINAL_FRACTION:.0%} of the episode's steps",
        _pendulum_upright_at_end,
    ),
    "Reacher-v5": SuccessRule(
        f"final fingertip-target distance < {REACHER_TOLERANCE} (from the observation)",
        _reacher_on_target,
    ),
    "bcserve/ReacherPixels-v0": SuccessRule(
        f"final fingertip-target distance < {REACHER_TOLERANCE} (from Reacher-v5's full observation)",
        _reacher_on_target,
    ),
    "bcserve/InvertedPendulumPixels-v0": _SURVIVE,
}
"""Rules used when the env's final info has no ``is_success``; other envs have none."""


@contextlib.contextmanager
def _quiet_construction() -> Iterator[None]:
    """Silence construction-time notes meant for env authors, not bcserve users.

    Gymnasium's Python warnings, and MuJoCo's compiler warnings (HalfCheetah's XML uses
    a deprecated attribute), which MuJoCo would otherwise print and append to a
    MUJOCO_LOG.TXT in the working directory; those go to the debug log instead.
    """
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(lambda message: _log.debug("MuJoCo: %s", message))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        mujoco.set_mju_user_warning(previous)


def _constructs(env_id: str) -> bool:
    try:
        with _quiet_construction():
            gym.make(env_id).close()
    except Exception:  # missing mujoco, renamed id, broken install: not supported here
        return False
    return True


@functools.cache
def supported_env_ids() -> tuple[str, ...]:
    """The candidate ids that construct in this installation (checked once per process)."""
    return tuple(env_id for env_id in CANDIDATE_ENV_IDS if _constructs(env_id))


def check_env_id(env_id: str) -> None:
    """Raise ``UnknownEnvError`` unless ``env_id`` is supported."""
    if env_id not in supported_env_ids():
        raise UnknownEnvError(env_id)


def make_env(env_id: str, *, max_steps: int | None = None) -> gym.Env:
    """One environment; ``max_steps`` shortens (never lengthens) its time limit."""
    check_env_id(env_id)
    limit = gym.spec(env_id).max_episode_steps
    if max_steps is not None and (limit is None or max_steps < limit):
        limit = max_steps
    with _quiet_construction():
        return gym.make(env_id, max_episode_steps=limit)


def _space_action_spec(space: gym.Space) -> ActionSpec:
    if isinstance(space, gym.spaces.Discrete):
        return ActionSpec("discrete", dim=1, num_actions=int(space.n))
    if isinstance(space, gym.spaces.Box):
        return ActionSpec(
            "continuous",
            dim=int(np.prod(space.shape)),
            low=[float(v) for v in space.low.ravel()],
            high=[float(v) for v in space.high.ravel()],
        )
    raise TypeError(f"unsupported action space {space}")


def _bounds(values: np.ndarray) -> list[float | None] | None:
    """Per-dimension bound with None for infinite entries; None when all are infinite."""
    flat = values.ravel()
    if not np.isfinite(flat).any():
        return None
    return [float(v) if np.isfinite(v) else None for v in flat]


@functools.cache
def _description(env_id: str) -> dict:
    from learning.envs.experts import has_expert  # here: experts build their envs with make_env

    env = make_env(env_id)
    try:
        obs_space, images = env.observation_space, {}
        if isinstance(obs_space, gym.spaces.Dict):  # a pixel env (learning.envs.pixels)
            cameras = obs_space["images"]
            assert isinstance(cameras, gym.spaces.Dict)
            images = {cam: list(box.shape or ()) for cam, box in cameras.items()}
            obs_space = obs_space["state"]
        assert isinstance(obs_space, gym.spaces.Box)
        rule = SUCCESS_RULES.get(env_id)
        return {
            "id": env_id,
            "observation": {
                "dim": int(np.prod(obs_space.shape)),
                "low": _bounds(obs_space.low),
                "high": _bounds(obs_space.high),
            },
            "images": images,
            "action": _space_action_spec(env.action_space).to_dict(),
            "max_episode_steps": env.spec.max_episode_steps if env.spec else None,
            "has_expert": has_expert(env_id),
            "success_rule": rule.text if rule else None,
        }
    finally:
        env.close()


def describe_env(env_id: str) -> dict:
    """Spaces, time limit, expert availability and success rule of one supported env.

    ``observation`` is the state vector's: ``dim`` (0 for a pixel env without state) and
    ``low``/``high``, per-dimension bounds (None for an infinite entry), or None when every
    entry is infinite. ``images`` maps each camera to its frame shape [H, W, C] (``{}``
    for a state env). ``action`` has ``ActionSpec.to_dict()`` keys.
    """
    check_env_id(env_id)
    return copy.deepcopy(_description(env_id))  # callers may mutate it


def list_envs() -> list[dict]:
    """``describe_env`` of every supported env, in catalogue order (cached per process)."""
    return [describe_env(env_id) for env_id in supported_env_ids()]


def action_spec(env_id: str) -> ActionSpec:
    """The env's action kind, size and box bounds."""
    return ActionSpec.from_dict(describe_env(env_id)["action"])
