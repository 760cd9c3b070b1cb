"""Every algorithm a training job can run, by name: the routes, the worker and ``/docs`` read
this one table (``learning.algos.jobs.Algorithm``)."""

from __future__ import annotations

from dataclasses import fields
from typing import Any

from learning.algos import airl, bc, bco, dagger, rl
from learning.algos.jobs import Algorithm

ALGORITHMS: dict[str, Algorithm] = {
    a.name: a for a in (bc.ALGORITHM, bco.ALGORITHM, dagger.ALGORITHM, airl.AIRL, airl.GAIL, rl.ALGORITHM)
}
DEFAULT_ALGORITHM = "bc"


def get_algorithm(name: str) -> Algorithm:
    """The registered algorithm ``name``; ValueError listing the known ones."""
    try:
        return ALGORITHMS[name]
    except KeyError:
        raise ValueError(f"algorithm: must be {' | '.join(ALGORITHMS)}, got {name!r}") from None


def options_for(algorithm: str, values: dict[str, Any]) -> Any:
    """``values`` (missing keys take their defaults) as ``algorithm``'s options; ValueError
    naming an unknown key or a value out of bounds."""
    cls = get_algorithm(algorithm).options
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        allowed = ", ".join(sorted(known)) or "none"
        raise ValueError(f"{unknown[0]}: unknown {algorithm} option (allowed: {allowed})")
    return cls(**values)
