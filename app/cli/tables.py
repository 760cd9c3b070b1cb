"""Plain-text output for people: aligned tables, key-value blocks and the small formats in them."""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from datetime import datetime
from typing import Any

_NUMBER = re.compile(r"^[-+]?(\d[\d,]*\.?\d*|\.\d+)(e[-+]?\d+)?%?$|^-$")


def table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """Columns padded to their widest cell, two spaces apart; numeric columns right-aligned."""
    cells = [[text(c) for c in row] for row in rows]
    widths = [max([len(h), *(len(r[i]) for r in cells)]) for i, h in enumerate(headers)]
    numeric = [bool(cells) and all(_NUMBER.match(r[i]) for r in cells) for i in range(len(headers))]

    def line(row: Sequence[str]) -> str:
        padded = [c.rjust(w) if num else c.ljust(w) for c, w, num in zip(row, widths, numeric, strict=True)]
        return "  ".join(padded).rstrip()

    return "\n".join([line([h.upper() for h in headers]), *(line(r) for r in cells)])


def fields(pairs: Sequence[tuple[str, Any]]) -> str:
    """``key   value`` lines with the values aligned; pairs whose value is None are left out."""
    shown = [(k, text(v)) for k, v in pairs if v is not None]
    width = max((len(k) for k, _ in shown), default=0)
    return "\n".join(f"{k.ljust(width)}  {v}".rstrip() for k, v in shown)


def text(value: Any) -> str:
    """One cell: numbers to 4 significant digits, times local to the minute, lists joined."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, datetime):
        return when(value)
    if isinstance(value, list | tuple):
        return ", ".join(text(v) for v in value) or "-"
    if isinstance(value, dict):
        return ", ".join(f"{k}={text(v)}" for k, v in value.items())
    return str(value).replace("\n", " ")


def when(moment: datetime | None) -> str:
    return "-" if moment is None else moment.astimezone().strftime("%Y-%m-%d %H:%M:%S")


def duration(start: datetime | None, end: datetime | None) -> str | None:
    """``12.3 s``, ``4 min 05 s``, ``1 h 02 min``; None without both ends."""
    if start is None or end is None:
        return None
    seconds = max((end - start).total_seconds(), 0.0)
    if seconds < 60:
        return f"{seconds:.1f} s"
    minutes, secs = divmod(round(seconds), 60)
    if minutes < 60:
        return f"{minutes} min {secs:02d} s"
    return f"{minutes // 60} h {minutes % 60:02d} min"


def action_space(action: dict[str, Any]) -> str:
    """``discrete(2)``, ``continuous(3)`` or ``none``."""
    kind = action.get("type", "?")
    if kind == "discrete":
        return f"discrete({action.get('num_actions')})"
    if kind == "continuous":
        return f"continuous({action.get('dim')})"
    return str(kind)


def cameras(images: dict[str, Any] | None) -> str:
    """``top 64x64x3, wrist 32x32x1`` or ``-``."""
    if not images:
        return "-"
    return ", ".join(f"{cam} {'x'.join(map(str, shape))}" for cam, shape in sorted(images.items()))


def percent(value: float | None) -> str:
    return "-" if value is None else f"{value:.0%}"


def plus_minus(mean: float | None, std: float | None) -> str:
    if mean is None:
        return "-"
    return f"{mean:.4g}" if std is None else f"{mean:.4g} +- {std:.3g}"


def alias_list(aliases: dict[str, int]) -> str:
    return ", ".join(f"{a}={v}" for a, v in sorted(aliases.items())) or "-"


def action_text(action: dict[str, Any]) -> str:
    low, high = action.get("low"), action.get("high")
    bounds = f" in [{text(low)}] .. [{text(high)}]" if low is not None and high is not None else ""
    return action_space(action) + bounds


def space_text(space: dict[str, Any]) -> str:
    """An action space as ``discrete(2)``; an observation as its state size (``-``: none)."""
    if space.get("type") in ("discrete", "continuous", "none"):
        return action_space(space)
    return f"state {space['dim']}" if space.get("dim") else "-"


def compact(value: Any) -> str | None:
    """A config value as compact JSON (``[256, 256]``, ``null``)."""
    return None if value is None else json.dumps(value, separators=(", ", ": "))


def metric_text(value: Any) -> str:
    """Scalars as they are; a per-epoch series as its length and last value; notes joined."""
    if isinstance(value, list) and value and all(isinstance(v, str) for v in value):
        return "; ".join(value)
    if isinstance(value, list) and value and isinstance(value[-1], int | float):
        return f"{len(value)} values, last {text(value[-1])}"
    return json.dumps(value, separators=(", ", ": ")) if isinstance(value, list | dict) else text(value)


def indent(block: str) -> str:
    return "\n".join(f"  {line}" for line in block.splitlines())


def when_iso(value: str | None) -> str:
    """An ISO time from a JSON answer, shown as ``when`` shows datetimes."""
    if not value:
        return "-"
    return when(datetime.fromisoformat(value.replace("Z", "+00:00")))
