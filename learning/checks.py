"""Value checks shared by every config (``TrainConfig``, the family configs, job options).

Each raises ``ValueError("<field>: must be <allowed>, got <value>")`` naming the field.
"""

from __future__ import annotations

import math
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
