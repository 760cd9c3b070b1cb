"""How an algorithm's options dataclass declares its fields: a default and closed bounds, once.

Each algorithm module defines its options with ``bounded`` fields (and a docstring per
field); the API's request schema (``app.schemas.training``) is built from those fields, so a
POST is refused with the same bounds that the learning core enforces.
"""

from __future__ import annotations

from dataclasses import field, fields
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
