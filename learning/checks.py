"""Value checks shared by every config (``TrainConfig``, the family configs, job options).

Each raises ``ValueError("<field>: must be <allowed>, got <value>")`` naming the field.
"""

from __future__ import annotations

import math
from dataclasses import field, fields
from typing import Any


def fail(name: str, allowed: str, value: Any) -> None:
    raise ValueError(f"{name}: must be {allowed}, got {value!r}")


def is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def is_real(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def check_int(name: str, value: Any, low: int, high: int | None = None) -> None:
    if not is_int(value) or value < low or (high is not None and value > high):
        fail(name, f"an integer in [{low}, {high}]" if high else f"an integer >= {low}", value)


def check_real(
    name: str,
    value: Any,
    low: float,
    high: float | None = None,
    *,
    low_open: bool = False,
    high_open: bool = True,
) -> None:
    ok = is_real(value) and (value > low if low_open else value >= low)
    if ok and high is not None:
        ok = value < high if high_open else value <= high
    if not ok:
        lb, rb = "(" if low_open else "[", ")" if high_open else "]"
        fail(name, f"a finite number in {lb}{low}, {high if high is not None else 'inf'}{rb}", value)


def check_bool(name: str, value: Any) -> None:
    if not isinstance(value, bool):
        fail(name, "true or false", value)


def check_choice(name: str, value: Any, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        fail(name, " | ".join(allowed), value)


def int_tuple(name: str, value: Any) -> tuple[int, ...]:
    if isinstance(value, str | bytes) or not hasattr(value, "__iter__"):
        fail(name, "a list of integers", value)
    items = tuple(value)
    if not all(is_int(v) for v in items):
        fail(name, "a list of integers", value)
    return items


def bounded(
    default: Any,
    ge: float | None = None,
    le: float | None = None,
    *,
    gt: float | None = None,
    lt: float | None = None,
    integer: bool | None = None,
) -> Any:
    """A dataclass field with its default and bounds, kept in the field's metadata: ``check_bounds``
    enforces them and the API's request schema (``app.schemas.configs``) documents them.
    ``ge``/``le`` are closed bounds, ``gt``/``lt`` open ones; ``integer`` defaults to whether
    the default (or, for a None default, every bound given) is an int."""
    if integer is None:
        given = [b for b in (ge, le, gt, lt) if b is not None]
        integer = is_int(default) if default is not None else all(is_int(b) for b in given)
    limits = {k: v for k, v in {"ge": ge, "le": le, "gt": gt, "lt": lt}.items() if v is not None}
    return field(default=default, metadata=limits | {"integer": integer})


def check_bounds(config: Any, prefix: str = "") -> None:
    """ValueError naming the first ``bounded`` field of ``config`` (as ``prefix`` + its name)
    outside its type or bounds (a None default allows None). Metadata without ``integer``
    describes a check the config makes in code (a bound that depends on another field)."""
    for f in fields(config):
        meta = f.metadata
        if "integer" not in meta:
            continue
        value = getattr(config, f.name)
        if value is None and f.default is None:
            continue
        name = prefix + f.name
        if meta["integer"]:
            check_int(name, value, meta.get("ge", -(2**63)), meta.get("le"))
        else:
            high = meta.get("le", meta.get("lt"))
            check_real(name, value, meta.get("gt", meta.get("ge", -math.inf)), high,
                       low_open="gt" in meta, high_open=high is None or "lt" in meta)
