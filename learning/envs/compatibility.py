"""Whether demonstrations fit a Gymnasium environment (observation size, action kind and size)."""

from __future__ import annotations

import re
from typing import Any

import numpy as np

from learning.data.demonstrations import ActionSpec, Demonstrations
from learning.data.formats import DataError

_ENV_ID = re.compile(r"[A-Za-z0-9_./\-]+")  # no "module:Env" ids: they import modules


def validate_against_env(demos: Demonstrations, env_id: str) -> ActionSpec:
    """Check observation size and action kind/size against a Gymnasium env.

    Returns the action spec with the env's bounds (continuous) or n (discrete).
    """
    observation_space, action_space = _env_spaces(env_id)
    from gymnasium import spaces

    try:
        observation_dim = spaces.flatdim(observation_space)
    except (ValueError, NotImplementedError) as err:
        raise DataError("env_id", f"{env_id} has an unsupported observation space") from err
    if demos.observation_dim != observation_dim:
        raise DataError(
            "observations",
            f"have {demos.observation_dim} dims but {env_id} observations have {observation_dim}",
        )
    if isinstance(action_space, spaces.Discrete):
        return _discrete_env_spec(demos, env_id, int(action_space.n))
    if isinstance(action_space, spaces.Box):
        return _box_env_spec(demos, env_id, action_space)
    raise DataError("env_id", f"{env_id} has a {action_space} action space; Discrete or Box only")


def _env_spaces(env_id: str) -> tuple[Any, Any]:
    if not isinstance(env_id, str) or not _ENV_ID.fullmatch(env_id):
        raise DataError("env_id", f"{env_id!r} is not a Gymnasium environment id like CartPole-v1")
    import gymnasium

    try:
        env = gymnasium.make(env_id)
    except Exception as err:  # any failure to build it means this id is unusable here
        raise DataError("env_id", f"{env_id} cannot be created: {err}") from err
    try:
        return env.observation_space, env.action_space
    finally:
        env.close()


def _discrete_env_spec(demos: Demonstrations, env_id: str, n: int) -> ActionSpec:
    spec = demos.action_spec
    if spec.type == "continuous":
        raise DataError(
            "actions",
            f"are continuous but {env_id} has {n} discrete actions; store integer action ids",
        )
    highest = int(demos.actions.max()) if demos.actions is not None else -1
    if spec.type == "discrete" and highest >= n:
        raise DataError("actions", f"hold action id {highest} but {env_id} has {n} (ids 0 to {n - 1})")
    return ActionSpec("discrete", 1, n)


def _box_env_spec(demos: Demonstrations, env_id: str, space: Any) -> ActionSpec:
    spec = demos.action_spec
    dim = int(np.prod(space.shape))
    if spec.type == "discrete":
        raise DataError(
            "actions",
            f"are discrete ids but {env_id} has continuous {dim}-dim actions; store floats",
        )
    if spec.type == "continuous" and spec.dim != dim:
        raise DataError("actions", f"have {spec.dim} dims but {env_id} actions have {dim}")
    low = _finite_bounds(np.asarray(space.low, np.float64).reshape(-1), spec.low)
    high = _finite_bounds(np.asarray(space.high, np.float64).reshape(-1), spec.high)
    return ActionSpec("continuous", dim, None, low, high)


def _finite_bounds(env: np.ndarray, data: list[float] | None) -> list[float] | None:
    """The env's bounds, falling back to the data's where the env's box is unbounded."""
    if np.isfinite(env).all():
        return [float(v) for v in env]
    if data is None:
        return None
    return [float(e) if np.isfinite(e) else d for e, d in zip(env, data, strict=True)]
