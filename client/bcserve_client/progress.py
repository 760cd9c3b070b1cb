"""A small text progress bar (tqdm-like, no dependency) drawn on stderr."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class ProgressBar:
    """``desc  42%|████▏     | 42/100 [00:03] status=running``; redrawn in place on a terminal."""

    def __init__(self, total: float, *, desc: str = "", unit: str = "%", width: int = 25,
                 stream: TextIO | None = None) -> None:
        self.total, self.desc, self.unit, self.width = total, desc, unit, width
        self.stream = stream or sys.stderr
        self.n = 0.0
        self.postfix = ""
        self.start = time.monotonic()
        self._last = ""
        self._tty = hasattr(self.stream, "isatty") and self.stream.isatty()

    def __enter__(self) -> ProgressBar:
        self.draw()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def update(self, n: float) -> None:
        self.set(self.n + n)

    def set(self, n: float, **postfix: object) -> None:
        self.n = min(n, self.total) if self.total else n
        if postfix:
            self.postfix = " ".join(f"{k}={v}" for k, v in postfix.items())
        self.draw()

    def line(self) -> str:
        elapsed = int(time.monotonic() - self.start)
        fraction = self.n / self.total if self.total else 0.0
        filled = round(fraction * self.width)
        bar = "█" * filled + " " * (self.width - filled)
        amount = f"{_size(self.n)}/{_size(self.total)}{self.unit}" if self.unit == "B" else ""
        parts = [self.desc, f"{fraction:4.0%}|{bar}|", amount, f"[{elapsed // 60:02d}:{elapsed % 60:02d}]",
                 self.postfix]
        return " ".join(p for p in parts if p)

    def draw(self) -> None:
        line = self.line()
        if line == self._last:
            return
        if self._tty:
            self.stream.write("\r" + line.ljust(len(self._last)))
        elif _untimed(line) != _untimed(self._last):  # a log file: only lines that say more
            self.stream.write(line + "\n")
        self._last = line
        self.stream.flush()

    def close(self) -> None:
        if self._tty:
            self.stream.write("\n")
            self.stream.flush()


def _untimed(line: str) -> str:
    head, _, tail = line.partition(" [")
    return head + tail.partition("]")[2]


def _size(n: float) -> str:
    for unit in ("", "k", "M", "G"):
        if abs(n) < 1000:
            return f"{n:.0f}{unit}" if unit == "" else f"{n:.1f}{unit}"
        n /= 1000
    return f"{n:.1f}T"
