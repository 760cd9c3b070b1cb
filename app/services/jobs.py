"""Creating jobs: the row is committed first, then its task is sent by name."""

from __future__ import annotations

import logging

from celery import Celery
from sqlalchemy.orm import Session

from app.db.models import Job, utcnow
from app.errors import Unavailable
from app.queue import send_job
from app.schemas.job_params import JobParams

log = logging.getLogger(__name__)


def submit_job(*, session: Session, celery: Celery, params: JobParams) -> Job:
    """Commit a queued job of ``params.kind``, then send its task. If the broker refuses, the
    job fails visibly."""
    kind = params.kind
    job = Job(kind=kind, status="queued", params=params.to_json())
    session.add(job)
    session.commit()
    try:
        send_job(celery, kind, job.id)
    except Exception as exc:  # any broker/transport error
        log.error("could not send job %s to the broker: %s", job.id, exc)
        job.status, job.finished_at = "failed", utcnow()
        job.error = f"the broker could not be reached: {exc}"
        session.commit()
        raise Unavailable(f"job {job.id} could not be queued: the broker is unreachable") from None
    return job
