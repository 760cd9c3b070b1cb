"""The options of each algorithm (bc none, bco, dagger): their defaults and bounds, once.

``train_bco`` and ``train_dagger`` take these; the API's request schema
(``app.schemas.training``) is built from their fields, so a POST is refused with the same
bounds that the learning core enforces.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

from learning.checks import check_int, check_real


def bounded(default: int | float, low: int | float, high: int | float) -> Any:
    """A field with its default and closed bounds [low, high] (kept in the field's metadata)."""
    return field(default=default, metadata={"ge": low, "le": high})


def check_bounds(options: Any) -> None:
    """ValueError naming the first field of ``options`` outside its type or bounds."""
    for f in fields(options):
        value, low, high = getattr(options, f.name), f.metadata["ge"], f.metadata["le"]
        if isinstance(f.default, int):
            check_int(f.name, value, low, high)
        else:
            check_real(f.name, value, low, high, high_open=False)


@dataclass(frozen=True)
class BcOptions:
    """Plain BC takes no options."""


@dataclass(frozen=True)
class BcoOptions:
    """BCO(alpha): exploration, inverse dynamics, relabelling, cloning, ``iterations`` times."""

    exploration_episodes: int = bounded(20, 1, 10_000)
    """Episodes explored per iteration (a random policy first, then the last iteration's)."""
    iterations: int = bounded(1, 1, 50)
    """BCO(alpha) rounds; 1 is plain BCO(0)."""

    def __post_init__(self) -> None:
        check_bounds(self)


@dataclass(frozen=True)
class DaggerOptions:
    """DAgger: train, roll the expert/learner mixture out, relabel by the expert, aggregate."""

    iterations: int = bounded(5, 1, 50)
    """Training rounds, iteration 0 (plain BC on the demonstrations) included; 1 is plain BC."""
    episodes_per_iteration: int = bounded(10, 1, 1000)
    """Episodes rolled out in each iteration after the first."""
    beta: float = bounded(0.5, 0.0, 1.0)
    """The expert acts with probability beta**i in iteration i."""

    def __post_init__(self) -> None:
        check_bounds(self)


AlgorithmOptions = BcOptions | BcoOptions | DaggerOptions
OPTIONS: dict[str, type[AlgorithmOptions]] = {"bc": BcOptions, "bco": BcoOptions, "dagger": DaggerOptions}
"""The options class of each algorithm."""


def options_for(algorithm: str, values: dict[str, Any]) -> AlgorithmOptions:
    """``values`` (missing keys take their defaults) as ``algorithm``'s options; ValueError
    naming an unknown key or a value out of bounds."""
    cls = OPTIONS[algorithm]
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        allowed = ", ".join(sorted(known)) or "none"
        raise ValueError(f"{unknown[0]}: unknown {algorithm} option (allowed: {allowed})")
    return cls(**values)
