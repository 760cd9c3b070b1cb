"""Database writes that wait out a short outage (a restart, a failover, a busy SQLite file)."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import TypeVar

from sqlalchemy.exc import DBAPIError, InterfaceError, OperationalError

from app.volumes import is_no_space

log = logging.getLogger(__name__)
T = TypeVar("T")


def is_transient(exc: BaseException) -> bool:
    """True for errors that a retry on a new connection may cure: the server went away,
    refused the connection, or (SQLite) the file was locked. Constraint errors are not, and
    nor is a full disk (SQLite's "database or disk is full"): waiting on it would only stall
    the job, which skips the checkpoint or fails naming the volume (``worker.runner``)."""
    if is_no_space(exc):
        return False
    if isinstance(exc, OperationalError | InterfaceError):
        return True
    return isinstance(exc, DBAPIError) and exc.connection_invalidated


def with_retries(fn: Callable[[], T], *, within_s: float, what: str) -> T:
    """``fn()``, run again (backing off to 5 s) while it fails with a transient database
    error, for at most ``within_s`` seconds; then the last error propagates.

    ``fn`` must be one whole transaction, so that running it again is safe.
    """
    deadline = time.monotonic() + within_s
    delay = 0.2
    while True:
        try:
            return fn()
        except DBAPIError as exc:
            remaining = deadline - time.monotonic()
            if not is_transient(exc) or remaining <= 0:
                raise
            log.warning("%s: database unavailable (%s); retrying in %.1fs", what, exc.orig, delay)
            time.sleep(min(delay, remaining))
            delay = min(delay * 2, 5.0)
