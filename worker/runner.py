"""The job lifecycle around a task: claim, progress, checkpoints, cancellation, finish.

The jobs table is the source of truth. Each delivery of a task claims the job with a new
lease; every later write is conditional on that lease, so when a job is redelivered (its
worker died) only the newest delivery can report or finish it.
"""

from __future__ import annotations

import logging
import time
import traceback
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import timedelta
from typing import Any

from sqlalchemy import select, update
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.db.models import Job, utcnow
from app.storage import ArtifactStore

log = logging.getLogger(__name__)
TERMINAL = ("succeeded", "failed", "cancelled")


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
    _last_report: float = field(default=0.0, repr=False)

    def load_checkpoint(self) -> bytes | None:
        if self.checkpoint_sha256 and self.store.exists(self.checkpoint_sha256):
            return self.store.read_bytes(self.checkpoint_sha256)
        return None

    def _update(self, session: Session, **values: Any) -> None:
        result = session.execute(
            update(Job).where(Job.id == self.job_id, Job.lease == self.lease).values(**values)
        )
        if result.rowcount == 0:  # type: ignore[attr-defined]
            raise LeaseLost(self.job_id)

    def report(self, progress: float, metrics: dict[str, Any] | None = None, *, force: bool = False) -> None:
        """Store progress and metrics (throttled), refresh the heartbeat, honour cancel."""
        now = time.monotonic()
        if not force and now - self._last_report < self.report_every_s:
            return
        self._last_report = now
        values: dict[str, Any] = {
            "progress": min(max(progress, 0.0), 1.0),
            "heartbeat_at": utcnow(),
        }
        if metrics is not None:
            values["metrics"] = metrics
        with self.factory.begin() as session:
            self._update(session, **values)
            if session.scalar(select(Job.cancel_requested).where(Job.id == self.job_id)):
                raise JobCancelled(self.job_id)

    def save_checkpoint(self, data: bytes) -> None:
        sha = self.store.put_bytes(data)
        old = self.checkpoint_sha256
        with self.factory.begin() as session:
            self._update(session, checkpoint_sha256=sha, heartbeat_at=utcnow())
        self.checkpoint_sha256 = sha
        if old and old != sha:
            self.store.delete(old)

    def finish(self, write: Callable[[Session], dict[str, Any]]) -> dict[str, Any]:
        """Run ``write`` and mark the job succeeded in one transaction; returns the result."""
        with self.factory.begin() as session:
            self._update(session, heartbeat_at=utcnow())
            result = write(session)
            self._update(session, status="succeeded", progress=1.0, result=result, finished_at=utcnow())
        if self.checkpoint_sha256:
            self.store.delete(self.checkpoint_sha256)
        return result


Handler = Callable[[JobContext], dict[str, Any] | None]


def _claim(factory: sessionmaker[Session], job_id: str, settings: Settings) -> JobContext | None:
    """Take the job for this delivery, or return None when there is nothing to run."""
    with factory.begin() as session:
        job = session.get(Job, job_id, with_for_update=True)
        if job is None:
            log.warning("job %s does not exist; dropping the task", job_id)
            return None
        if job.status in TERMINAL:
            log.info("job %s is already %s; nothing to do", job_id, job.status)
            return None
        if job.cancel_requested:
            job.status, job.finished_at = "cancelled", utcnow()
            return None
        job.attempts += 1
        if job.attempts > settings.max_job_attempts:
            job.status, job.finished_at = "failed", utcnow()
            job.error = (
                f"gave up after {settings.max_job_attempts} attempts: "
                "the worker running this job was lost each time"
            )
            return None
        job.status, job.lease = "running", uuid.uuid4().hex
        job.started_at = job.started_at or utcnow()
        job.heartbeat_at = utcnow()
        return JobContext(
            job_id=job.id,
            params=dict(job.params),
            lease=job.lease,
            factory=factory,
            store=None,  # type: ignore[arg-type]  # filled by run_job
            settings=settings,
            checkpoint_sha256=job.checkpoint_sha256,
            metrics=dict(job.metrics or {}),
        )


def _end(ctx: JobContext, status: str, error: str | None) -> None:
    with ctx.factory.begin() as session:
        ctx._update(session, status=status, error=error, finished_at=utcnow())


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
        result = handler(ctx)
        if result is not None:  # handlers that did not call ctx.finish themselves
            ctx.finish(lambda _session: result)
    except LeaseLost:
        log.info("job %s was taken over by a newer delivery", job_id)
    except JobCancelled:
        _end(ctx, "cancelled", None)
    except Exception as exc:
        log.error("job %s failed:\n%s", job_id, traceback.format_exc())
        try:
            _end(ctx, "failed", f"{type(exc).__name__}: {exc}")
        except LeaseLost:
            pass


def stale_running_jobs(factory: sessionmaker[Session], settings: Settings) -> list[tuple[str, str]]:
    """(id, kind) of running jobs whose heartbeat stopped: their worker died with them."""
    cutoff = utcnow() - timedelta(seconds=settings.stale_job_after_s)
    with factory() as session:
        rows = session.execute(
            select(Job.id, Job.kind).where(Job.status == "running", Job.heartbeat_at < cutoff)
        )
        return [(r[0], r[1]) for r in rows]
