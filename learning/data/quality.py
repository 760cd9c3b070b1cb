"""What the Dataset response says about demonstrations: statistics and advice (warnings)."""

from __future__ import annotations

import numpy as np

from learning.data.demonstrations import Demonstrations


def describe(demos: Demonstrations) -> dict:
    """The statistics of the Dataset response."""
    returns = demos.episode_returns()
    return {
        "num_episodes": demos.num_episodes,
        "num_transitions": demos.num_transitions,
        "observation_dim": demos.observation_dim,
        "images": {cam: list(shape) for cam, shape in demos.image_shapes.items()},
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
    """Advice about the data; never blocks an upload. Frames are not examined (the state
    checks skip a dataset without state)."""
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
    if demos.num_transitions < 2 or demos.observation_dim == 0:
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
    if demos.observation_dim == 0:  # camera-only: equal actions alone are no duplicate
        return None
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
