"""The job reaper: every worker re-sends the jobs that lost their worker or their message.

A thread in each worker's main process sweeps the jobs table every ``reap_every_s``:

- a *running* job whose heartbeat is older than ``stale_job_after_s`` lost its worker
  (SIGKILL, power loss, a pool process killed): its task is sent again, and the next
  delivery takes a new lease and resumes from the job's last checkpoint;
- a *queued* job that no worker claimed within ``queued_job_resend_after_s`` may have lost
  its message (a broker restarted without persistence, the API died between commit and
  send), or may just be waiting its turn; re-sends back off (``is_due``) for the latter.

This does not wait for a broker to redeliver: Redis would only after its visibility timeout,
and kombu's SQLAlchemy transport (the embedded broker) never redelivers. Each re-send is
claimed by a compare-and-set UPDATE of ``jobs.sent_at``, so when several workers' reapers see
the same job only one sends it; an extra message is harmless anyway, because a delivery of
a job that is finished, or running elsewhere with a live heartbeat, is dropped
(``worker.runner``). After the reaper itself lost the database, it leaves running jobs
alone for one more ``stale_job_after_s``: their heartbeats stopped for the same outage.
Clocks of the machines sharing a database are assumed to agree (NTP) to well under
``stale_job_after_s``.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from datetime import datetime, timedelta

from sqlalchemy import ColumnElement, Row, and_, or_, select, update
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import InstrumentedAttribute, Session, sessionmaker

from app.config import Settings
from app.db.models import Job, utcnow
from app.db.session import make_engine, make_sessionmaker

log = logging.getLogger(__name__)
Send = Callable[[str, str], None]
"""``send(kind, job_id)``: put the job's task on its queue."""


def _silent_since(job: Row) -> datetime:
    """Since when nothing has been heard of the job: its last heartbeat, or its creation."""
    return job.heartbeat_at if job.status == "running" else job.created_at


def is_due(job: Row, settings: Settings, now: datetime) -> bool:
    """Whether to send the job's task again now.

    It is due once it has been silent longer than its threshold (``stale_job_after_s`` for
    running jobs, ``queued_job_resend_after_s`` for queued ones). Re-sends back off: after
    one, the next waits at least as long again as the job had been silent then, so a job
    that waits hours behind a long training is sent a handful of times, not every minute.
    """
    threshold = settings.stale_job_after_s if job.status == "running" else settings.queued_job_resend_after_s
    since = _silent_since(job)
    if now - since < timedelta(seconds=threshold):
        return False
    if job.sent_at is None or job.sent_at <= since:
        return True
    return now - job.sent_at >= max(timedelta(seconds=threshold), job.sent_at - since)


def _same(column: InstrumentedAttribute[datetime | None], value: datetime | None) -> ColumnElement[bool]:
    return column.is_(None) if value is None else column == value


def reap(
    factory: sessionmaker[Session], settings: Settings, send: Send, *, running: bool = True
) -> list[str]:
    """Re-send every due job (running ones only if ``running``); returns their ids."""
    now = utcnow()
    stale = now - timedelta(seconds=settings.stale_job_after_s)
    unclaimed = now - timedelta(seconds=settings.queued_job_resend_after_s)
    silent = [and_(Job.status == "queued", Job.created_at < unclaimed)]
    if running:
        silent.append(and_(Job.status == "running", Job.heartbeat_at < stale))
    columns = (Job.id, Job.kind, Job.status, Job.heartbeat_at, Job.created_at, Job.sent_at)
    with factory() as session:
        candidates = [job for job in session.execute(select(*columns).where(or_(*silent)))]
    resent = []
    for job in candidates:
        if not is_due(job, settings, now):
            continue
        with factory.begin() as session:
            # Compare-and-set on what was read: only one reaper wins, and not if the job moved on.
            unchanged = (_same(Job.sent_at, job.sent_at), _same(Job.heartbeat_at, job.heartbeat_at))
            claimed = session.execute(
                update(Job).where(Job.id == job.id, Job.status == job.status, *unchanged).values(sent_at=now)
            )
            if claimed.rowcount != 1:  # type: ignore[attr-defined]
                continue  # another worker's reaper got there first, or the job moved on
            why = "no worker claimed it" if job.status == "queued" else "its heartbeat stopped"
            log.warning("job reaper: re-sending %s job %s: %s", job.kind, job.id, why)
            send(job.kind, job.id)  # inside the transaction: a failed send un-claims the re-send
        resent.append(job.id)
    return resent


class Reaper:
    """Runs ``reap`` every ``reap_every_s`` in a daemon thread until ``stop``."""

    def __init__(self, settings: Settings, send: Send) -> None:
        self.settings, self.send = settings, send
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="job-reaper", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)

    def _run(self) -> None:
        settings = self.settings
        # Unpooled: no idle connection for a pool process forked later to inherit.
        engine = make_engine(settings.database_url, pooled=False)
        factory = make_sessionmaker(engine)
        grace_until, failing = 0.0, False
        try:
            while True:
                try:
                    reap(factory, settings, self.send, running=time.monotonic() >= grace_until)
                    if failing:
                        log.warning("job reaper: the database is back")
                    failing = False
                except DBAPIError as exc:
                    grace_until = time.monotonic() + settings.reap_every_s + settings.stale_job_after_s
                    if not failing:
                        log.warning("job reaper: database unavailable (%s)", exc.orig)
                    failing = True
                except Exception:  # the broker refused a send, ...: the next sweep tries again
                    log.exception("job reaper: sweep failed")
                if self._stop.wait(settings.reap_every_s):
                    return
        finally:
            engine.dispose()
