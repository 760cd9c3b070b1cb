"""Demonstration datasets: load, validate against an environment, describe, warn, save.

Parsing lives in the reader modules (npz, hdf5, jsonl; shared checks in :mod:`learning.formats`);
this module is what the service calls. Every rejection is a :class:`DataError` naming the field at fault.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from numbers import Integral
from pathlib import Path
from typing import Any

import numpy as np

from learning.demos import ActionSpec, Demonstrations
from learning.detect import detect_format
from learning.formats import DataError, build_demonstrations
from learning.hdf5 import read_minari, read_robomimic
from learning.jsonl import episodes_to_demonstrations, read_jsonl
from learning.npz import read_npz

__all__ = [
    "DataError",
    "build_demonstrations",
    "demonstrations_from_episodes",
    "describe",
    "detect_format",
    "load_demonstrations",
    "save_canonical",
    "validate_against_env",
    "validate_goal_dims",
    "warnings",
]

_READERS = {"npz": read_npz, "minari": read_minari, "robomimic": read_robomimic, "jsonl": read_jsonl}


def load_demonstrations(path: str | Path) -> tuple[Demonstrations, str]:
    """Parse a file of any accepted format; returns the demonstrations and the format name."""
    fmt = detect_format(path)
    try:
        return _READERS[fmt](path), fmt
    except MemoryError:
        raise DataError("file", "is too large to load into memory") from None


def demonstrations_from_episodes(episodes: list[dict]) -> Demonstrations:
    """The JSON request body form: a list of JSON Lines style episode objects."""
    if not isinstance(episodes, list):
        raise DataError("episodes", "must be a list of episode objects")
    return episodes_to_demonstrations((f"episodes[{i}]", e) for i, e in enumerate(episodes))


def save_canonical(demos: Demonstrations, path: str | Path) -> None:
    """Write the canonical uncompressed .npz that ``load_demonstrations`` reads back exactly."""
    arrays: dict[str, Any] = {"observations": demos.observations, "episode_ids": demos.episode_ids}
    optional = {
        "actions": demos.actions,
        "rewards": demos.rewards,
        "terminals": demos.terminals,
        "truncations": demos.truncations,
        "next_observations": demos.next_observations,
    }
    arrays |= {name: array for name, array in optional.items() if array is not None}
    spec = demos.action_spec
    if spec.type == "discrete" and spec.num_actions is not None:
        arrays["num_actions"] = np.asarray(spec.num_actions, dtype=np.int64)
    if spec.type == "continuous" and spec.low is not None and spec.high is not None:
        arrays["action_low"] = np.asarray(spec.low, dtype=np.float64)
        arrays["action_high"] = np.asarray(spec.high, dtype=np.float64)
    with open(path, "wb") as f:  # a file object: np.savez would otherwise append ".npz"
        np.savez(f, allow_pickle=False, **arrays)


# --- against an environment ------------------------------------------------------------------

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


def validate_goal_dims(goal_dims: str | Sequence[int] | None, observation_dim: int) -> list[int]:
    """Parse "0,3,4" or [0, 3, 4] into distinct observation indices, in the given order."""
    if goal_dims is None or (isinstance(goal_dims, str) and not goal_dims.strip()):
        return []
    items = goal_dims.split(",") if isinstance(goal_dims, str) else list(goal_dims)
    dims = [_goal_index(item) for item in items]
    for dim in dims:
        if not 0 <= dim < observation_dim:
            raise DataError(
                "goal_dims", f"index {dim} is out of range: observations have dims 0 to"
                f" {observation_dim - 1}",
            )  # fmt: skip
    repeated = [d for i, d in enumerate(dims) if d in dims[:i]]
    if repeated:
        raise DataError("goal_dims", f"index {repeated[0]} appears more than once")
    if len(dims) == observation_dim:
        raise DataError("goal_dims", "covers every observation dim; leave some for the state")
    return dims


def _goal_index(item: Any) -> int:
    if isinstance(item, str) and re.fullmatch(r"\s*[+-]?[0-9]+\s*", item):
        return int(item)
    if isinstance(item, Integral) and not isinstance(item, bool | np.bool_):
        return int(item)
    raise DataError("goal_dims", f"{item!r} is not an integer index; use e.g. 0,3,4")


# --- statistics and warnings -------------------------------------------------------------------


def describe(demos: Demonstrations) -> dict:
    """The statistics of the Dataset response."""
    returns = demos.episode_returns()
    return {
        "num_episodes": demos.num_episodes,
        "num_transitions": demos.num_transitions,
        "observation_dim": demos.observation_dim,
        "action": demos.action_spec.to_dict(),
        "episode_return": None if returns is None else _summary(returns),
        "episode_length": _summary(demos.episode_lengths()),
    }


def _summary(values: np.ndarray) -> dict[str, float]:
    return {
        "mean": float(np.mean(values)),
        "std": float(np.std(values)),
        "min": float(np.min(values)),
        "max": float(np.max(values)),
    }


_TASK_FAMILIES = (  # (family, recommended episodes low-high, env name prefixes)
    ("simple control", 10, 50, ("CartPole", "MountainCar", "Acrobot", "Pendulum",
                                "InvertedPendulum", "InvertedDoublePendulum", "Reacher",
                                "LunarLander")),
    ("manipulation", 100, 500, ("Pusher", "Fetch", "Hand", "Adroit", "Kitchen", "FrankaKitchen",
                                "Lift", "Can", "Square", "Transport", "ToolHang", "PickPlace",
                                "NutAssembly", "Stack", "Door")),
    ("locomotion", 500, 2000, ("HalfCheetah", "Hopper", "Walker2d", "Ant", "Humanoid",
                               "Swimmer", "BipedalWalker")),
)  # fmt: skip
_SIMPLE_CONTROL_MAX_OBS_DIM = 10
"""Without a known env, up to this many observation dims counts as simple control."""


def warnings(demos: Demonstrations, env_id: str | None = None) -> list[str]:
    """Advice about the data; never blocks an upload."""
    found = [
        _few_demonstrations(demos, env_id),
        _constant_features(demos),
        _duplicates(demos),
        _integral_continuous_actions(demos),
    ]
    if demos.actions is None:
        found.append("observation-only dataset (no actions): usable for BCO, not for BC or DAgger")
    if demos.rewards is None:
        found.append("no rewards: evaluations cannot report a normalized score against this data")
    return [w for w in found if w]


def _few_demonstrations(demos: Demonstrations, env_id: str | None) -> str | None:
    family, low, high, basis = _task_family(env_id, demos.observation_dim)
    if demos.num_episodes >= low:
        return None
    return (
        f"only {demos.num_episodes} demonstration episode(s): the rule of thumb for {family}"
        f" is {low}-{high} ({basis}); fewer usually gives a policy that drifts away from the"
        " demonstrated states - collect more, or use DAgger"
    )


def _task_family(env_id: str | None, observation_dim: int) -> tuple[str, int, int, str]:
    name = (env_id or "").rsplit("/", 1)[-1]
    for family, low, high, prefixes in _TASK_FAMILIES:
        if name.startswith(prefixes):
            return f"{family} tasks", low, high, f"{env_id} is {family}"
    guess = "without a known env_id" if not env_id else f"{env_id} is not a known task"
    limit = _SIMPLE_CONTROL_MAX_OBS_DIM
    if observation_dim <= limit:
        basis = f"guessed from observation_dim {observation_dim} <= {limit}, {guess}"
        return "simple control tasks", 10, 50, basis
    basis = f"guessed from observation_dim {observation_dim} > {limit}, {guess}"
    return "manipulation (100-500) or locomotion (500-2000) tasks", 100, 2000, basis


def _constant_features(demos: Demonstrations) -> str | None:
    if demos.num_transitions < 2:
        return None
    spread = demos.observations.max(axis=0) - demos.observations.min(axis=0)
    constant = np.flatnonzero(spread == 0)
    if not constant.size:
        return None
    shown = ", ".join(str(i) for i in constant[:20]) + (" ..." if constant.size > 20 else "")
    return (
        f"{constant.size} observation feature(s) never change (indices {shown}): they carry"
        " no information; consider dropping them with observation_mask"
    )


def _duplicates(demos: Demonstrations) -> str | None:
    columns = [demos.observations] + ([] if demos.actions is None else [demos.actions])
    hashes = np.sort(_row_hashes(columns))  # sorting beats np.unique's hash table here
    repeats = int(np.count_nonzero(hashes[1:] == hashes[:-1]))
    if repeats == 0:
        return None
    what = "(observation, action) pair" if demos.actions is not None else "observation"
    return (
        f"{repeats} of {demos.num_transitions} transitions ({repeats / demos.num_transitions:.1%})"
        f" repeat an earlier {what} exactly; they overweight those states - deduplicate"
        " if the data was copied by mistake"
    )


def _row_hashes(arrays: list[np.ndarray]) -> np.ndarray:
    """(T,) uint64: per row, a sum of splitmix64-mixed (column, 32-bit word) pairs."""
    length = len(arrays[0])
    words_per_row = sum(a.itemsize * int(np.prod(a.shape[1:])) // 4 for a in arrays)
    step = max(1, (1 << 18) // max(1, words_per_row))
    column = np.arange(words_per_row, dtype=np.uint64) << np.uint64(32)
    hashes = np.empty(length, np.uint64)
    for start in range(0, length, step):
        rows = [_words(a[start : start + step]) for a in arrays]
        hashes[start : start + step] = _splitmix64(np.hstack(rows) | column).sum(axis=1)
    return hashes


def _words(chunk: np.ndarray) -> np.ndarray:
    """Rows of a chunk as uint64-widened 32-bit words (-0.0 counted as 0.0)."""
    if chunk.dtype.kind == "f":
        chunk = chunk + chunk.dtype.type(0)
    rows = np.ascontiguousarray(chunk).reshape(len(chunk), -1)
    return rows.view(np.uint32).astype(np.uint64)


def _splitmix64(x: np.ndarray) -> np.ndarray:
    x = x + np.uint64(0x9E3779B97F4A7C15)
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def _integral_continuous_actions(demos: Demonstrations) -> str | None:
    actions = demos.actions
    if demos.action_spec.type != "continuous" or actions is None:
        return None
    step = max(1, (1 << 18) // actions.shape[1])
    for start in range(0, len(actions), step):  # chunks: real float data exits at once
        chunk = actions[start : start + step]
        if not np.array_equal(chunk, np.round(chunk)):
            return None
    if np.unique(actions).size > 32:
        return None
    return (
        "continuous actions take only whole-number values; if they are discrete action ids,"
        " store them as integers"
    )
