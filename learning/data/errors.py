"""The one exception a rejected dataset raises (re-exported by :mod:`learning.data.formats`)."""

from __future__ import annotations


class DataError(ValueError):
    """A dataset was rejected: ``field`` names the array, key or line at fault, ``detail`` why."""

    def __init__(self, field: str, detail: str) -> None:
        super().__init__(f"{field}: {detail}")
        self.field = field
        self.detail = detail


class DataTooLarge(DataError):
    """A dataset over a size bound (an archive or decompression bomb): a 413, not a 422."""
