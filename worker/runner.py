"""The job lifecycle around a task: claim, progress, checkpoints, cancellation, finish.

The jobs table is the source of truth. Each delivery of a task claims the job with a new
lease; every later write is conditional on that lease (and on the job still running), so
when a job is redelivered (its worker died) only the newest delivery can report or finish
it. A delivery of a job that is running elsewhere with a live heartbeat is dropped: the
job reaper (``worker.reaper``) re-sends a job only once its heartbeat has stopped.

While a job runs, a thread refreshes its heartbeat every ``heartbeat_every_s``, whatever
the handler is doing. Every write waits out a short database outage (``worker.retry``);
progress reports that cannot be stored are skipped instead, so training goes on.

A full disk: a checkpoint that cannot be stored is skipped (the next one tries again, and
the job's metrics count it: ``checkpoints_failed``, ``checkpoint_error``); a checkpoint
that does not match its sha256 is discarded and the job starts over; a job fails only
when its result cannot be stored, with ``no space left on <volume>`` as its error.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
import traceback
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import timedelta
from typing import Any, TypeVar

from sqlalchemy import select, update
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.db.models import FINISHED_STATUSES, Job, utcnow
from app.storage import ArtifactCorrupted, ArtifactStore
from app.volumes import full_volume, is_no_space, no_space_message, volumes
from worker.retry import is_transient, with_retries

log = logging.getLogger(__name__)
T = TypeVar("T")


class JobCancelled(Exception):
    """The job's cancel flag was set; raised from a progress report."""


class LeaseLost(Exception):
    """A newer delivery of the same job took it over; this one must stop quietly."""


@dataclass
class JobContext:
    """What a job handler may use: its parameters, progress reports, checkpoints."""

    job_id: str
    params: dict[str, Any]
    lease: str
    factory: sessionmaker[Session]
    store: ArtifactStore
    settings: Settings
    checkpoint_sha256: str | None
    metrics: dict[str, Any] = field(default_factory=dict)
    """The metrics stored so far (a resumed job continues them)."""
    report_every_s: float = 0.5
    lost: bool = False
    """Set by the heartbeat when a newer delivery took the job over."""
    finished: bool = False
    storage_notes: dict[str, Any] = field(default_factory=dict)
    """Checkpoints skipped or discarded, added to every metrics report."""
    _last_report: float = field(default=0.0, repr=False)

    def load_checkpoint(self) -> bytes | None:
        """The job's checkpoint (checked against its sha256), or None: none, or a corrupted
        one (quarantined by the store; the job starts over and its metrics say so)."""
        if self.checkpoint_sha256 and self.store.exists(self.checkpoint_sha256):
            try:
                return self.store.read_bytes(self.checkpoint_sha256)
            except ArtifactCorrupted as exc:
                log.error("job %s: %s; starting over", self.job_id, exc)
                self.storage_notes["checkpoint_discarded"] = f"{self.checkpoint_sha256}: corrupted"
        return None

    def no_space(self, exc: BaseException) -> str:
        """``no space left on <mount> (<volume>): <n> free`` for a full-disk error."""
        return no_space_message(full_volume(exc, volumes(self.settings)))

    def _update(self, session: Session, **values: Any) -> None:
        result = session.execute(
            update(Job)
            .where(Job.id == self.job_id, Job.lease == self.lease, Job.status == "running")
            .values(**values)
        )
        if result.rowcount == 0:  # type: ignore[attr-defined]
            raise LeaseLost(self.job_id)

    def transaction(self, what: str, fn: Callable[[Session], T]) -> T:
        """``fn(session)`` in one transaction, retried through a short database outage."""
        return _transaction(self.factory, self.settings, f"job {self.job_id}: {what}", fn)

    def report(self, progress: float, metrics: dict[str, Any] | None = None, *, force: bool = False) -> None:
        """Store progress and metrics (throttled), refresh the heartbeat, honour cancel.

        A report that is not forced is skipped while the database is unreachable, and any
        report while its disk is full."""
        if self.lost:
            raise LeaseLost(self.job_id)
        now = time.monotonic()
        if not force and now - self._last_report < self.report_every_s:
            return
        self._last_report = now
        values: dict[str, Any] = {
            "progress": min(max(progress, 0.0), 1.0),
            "heartbeat_at": utcnow(),
        }
        if metrics is not None:
            values["metrics"] = {**metrics, **self.storage_notes} if self.storage_notes else metrics

        def write(session: Session) -> bool:
            self._update(session, **values)
            return bool(session.scalar(select(Job.cancel_requested).where(Job.id == self.job_id)))

        try:
            if force:
                cancelled = self.transaction("progress", write)
            else:
                with self.factory.begin() as session:
                    cancelled = write(session)
        except DBAPIError as exc:
            if is_no_space(exc):  # the job goes on; its result is what must be stored
                log.warning("job %s: progress not stored (%s)", self.job_id, self.no_space(exc))
                return
            if force or not is_transient(exc):
                raise
            return  # the heartbeat says the database is away; the next report tries again
        if cancelled:
            raise JobCancelled(self.job_id)

    def save_checkpoint(self, data: bytes) -> bool:
        """Store a checkpoint and point the job at it; False if the disk was full (skipped:
        the job goes on from the previous checkpoint, and the next one tries again)."""
        old = self.checkpoint_sha256
        try:
            sha = self.store.put_bytes(data)
            self.transaction(
                "checkpoint",
                lambda session: self._update(session, checkpoint_sha256=sha, heartbeat_at=utcnow()),
            )
        except Exception as exc:  # one stored but not recorded is an orphan for the sweep
            if not is_no_space(exc):
                raise
            error = self.no_space(exc)
            failed = self.storage_notes.get("checkpoints_failed", 0) + 1
            self.storage_notes.update(checkpoints_failed=failed, checkpoint_error=error)
            log.warning("job %s: checkpoint skipped (%s)", self.job_id, error)
            return False
        self.checkpoint_sha256 = sha
        if old and old != sha:
            self.store.delete(old)
        return True

    def finish(self, write: Callable[[Session], dict[str, Any]]) -> dict[str, Any]:
        """Run ``write`` and mark the job succeeded in one transaction; returns the result.

        ``write`` may run more than once (a retried transaction): it only adds rows."""

        def succeed(session: Session) -> dict[str, Any]:
            self._update(session, heartbeat_at=utcnow())
            result = write(session)
            self._update(session, status="succeeded", progress=1.0, result=result, finished_at=utcnow())
            return result

        result = self.transaction("finish", succeed)
        self.finished = True
        if self.checkpoint_sha256:
            self.store.delete(self.checkpoint_sha256)
        return result


class Heartbeat:
    """Refreshes a running job's heartbeat from a thread every ``heartbeat_every_s``."""

    def __init__(self, ctx: JobContext) -> None:
        self.ctx = ctx
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"heartbeat-{ctx.job_id[:8]}", daemon=True)

    def __enter__(self) -> Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *_: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)  # a beat stuck on a dead server must not hold the job

    def _run(self) -> None:
        ctx, failing = self.ctx, False
        while not self._stop.wait(ctx.settings.heartbeat_every_s):
            try:
                with ctx.factory.begin() as session:
                    ctx._update(session, heartbeat_at=utcnow())
            except LeaseLost:
                ctx.lost = True  # the handler stops at its next report
                return
            except DBAPIError as exc:  # an outage: the job goes on, the next beat tries again
                if not failing:
                    log.warning("job %s: heartbeat not stored (%s)", ctx.job_id, exc.orig)
                failing = True
                continue
            if failing:
                log.warning("job %s: heartbeat stored again", ctx.job_id)
                failing = False


Handler = Callable[[JobContext], dict[str, Any] | None]


def _transaction(
    factory: sessionmaker[Session], settings: Settings, what: str, fn: Callable[[Session], T]
) -> T:
    def attempt() -> T:
        with factory.begin() as session:
            return fn(session)

    return with_retries(attempt, within_s=settings.db_retry_s, what=what)


def worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def _claim(factory: sessionmaker[Session], job_id: str, settings: Settings) -> JobContext | None:
    """Take the job for this delivery, or return None when there is nothing to run."""
    lease = _transaction(factory, settings, f"job {job_id}: claim", lambda s: _take(s, job_id, settings))
    if lease is None:
        return None
    with factory() as session:
        job = session.get(Job, job_id)
        assert job is not None
        return JobContext(
            job_id=job.id,
            params=dict(job.params),
            lease=lease,
            factory=factory,
            store=None,  # type: ignore[arg-type]  # filled by run_job
            settings=settings,
            checkpoint_sha256=job.checkpoint_sha256,
            metrics=dict(job.metrics or {}),
        )


def _take(session: Session, job_id: str, settings: Settings) -> str | None:
    """The new lease of this delivery, or None (the job is gone, done, or alive elsewhere)."""
    job = session.get(Job, job_id, with_for_update=True)
    if job is None:
        log.warning("job %s does not exist; dropping the task", job_id)
        return None
    if job.status in FINISHED_STATUSES:
        log.info("job %s is already %s; nothing to do", job_id, job.status)
        return None
    if job.cancel_requested:
        job.status, job.finished_at = "cancelled", utcnow()
        return None
    if job.status == "running" and not heartbeat_stopped(job, settings):
        log.info("job %s is running on %s: dropping this duplicate delivery", job_id, job.worker)
        return None
    job.attempts += 1
    if job.attempts > settings.max_job_attempts:
        job.status, job.finished_at = "failed", utcnow()
        job.error = (
            f"gave up after {settings.max_job_attempts} attempts: "
            "the worker running this job was lost each time"
        )
        return None
    job.status, job.lease, job.worker = "running", uuid.uuid4().hex, worker_name()
    job.started_at = job.started_at or utcnow()
    job.heartbeat_at = utcnow()
    return job.lease


def heartbeat_stopped(job: Job, settings: Settings) -> bool:
    """Whether a running job's heartbeat is older than ``stale_job_after_s``: its worker died."""
    cutoff = utcnow() - timedelta(seconds=settings.stale_job_after_s)
    return job.heartbeat_at is None or job.heartbeat_at < cutoff


def _end(ctx: JobContext, status: str, error: str | None) -> None:
    ctx.transaction(
        status, lambda session: ctx._update(session, status=status, error=error, finished_at=utcnow())
    )


def run_job(
    job_id: str,
    handler: Handler,
    *,
    factory: sessionmaker[Session],
    store: ArtifactStore,
    settings: Settings,
) -> None:
    """Claim, run and close a job. Failures end the job ``failed`` with a readable error."""
    ctx = _claim(factory, job_id, settings)
    if ctx is None:
        return
    ctx.store = store
    try:
        with Heartbeat(ctx):
            result = handler(ctx)
            if not ctx.finished:  # a handler that did not call ctx.finish itself
                ctx.finish(lambda _session: result or {})
    except LeaseLost:
        log.info("job %s was taken over by a newer delivery", job_id)
    except JobCancelled:
        _end(ctx, "cancelled", None)
    except DBAPIError as exc:
        if not is_transient(exc):
            _fail(ctx, exc)
            return
        # Not the job's fault: its heartbeat has stopped, so the job reaper re-sends it once
        # the database is back, and the next delivery resumes from the last checkpoint.
        log.error("job %s stopped, the database stayed unreachable: %s", job_id, exc.orig)
    except Exception as exc:
        _fail(ctx, exc)


def _fail(ctx: JobContext, exc: BaseException) -> None:
    log.error("job %s failed:\n%s", ctx.job_id, traceback.format_exc())
    error = ctx.no_space(exc) if is_no_space(exc) else f"{type(exc).__name__}: {exc}"
    try:
        _end(ctx, "failed", error)
    except LeaseLost:
        pass
    except DBAPIError as write_error:  # e.g. SQLite full too: the reaper re-sends it later
        log.error("job %s: its failure could not be stored either: %s", ctx.job_id, write_error.orig)
