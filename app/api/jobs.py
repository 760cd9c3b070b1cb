"""Jobs: one resource for training, evaluation, collection and DAgger."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import Response
from sqlalchemy import func, select

from app.curves import irl_rows, render_curves
from app.db.models import Job, utcnow
from app.deps import Limit, Offset, SessionDep
from app.errors import Conflict, NotFound
from app.openapi import binary, problems
from app.schemas.jobs import TERMINAL, TRAINING_KINDS, JobKind, JobPublic, JobsPublic, JobStatus

router = APIRouter(prefix="/jobs", tags=["jobs"])


def get_job_or_404(session, job_id: str) -> Job:  # type: ignore[no-untyped-def]
    job = session.get(Job, job_id)
    if job is None:
        raise NotFound(f"job {job_id!r} does not exist")
    return job


@router.get("", response_model=JobsPublic)
def list_jobs(
    session: SessionDep,
    status: JobStatus | None = None,
    kind: JobKind | None = None,
    limit: Limit = 50,
    offset: Offset = 0,
) -> JobsPublic:
    query = select(Job)
    if status:
        query = query.where(Job.status == status)
    if kind:
        query = query.where(Job.kind == kind)
    count = session.scalar(select(func.count()).select_from(query.subquery())) or 0
    rows = session.scalars(query.order_by(Job.created_at.desc()).limit(limit).offset(offset))
    return JobsPublic(data=[JobPublic.model_validate(j) for j in rows], count=count)


@router.get("/{job_id}", response_model=JobPublic)
def get_job(job_id: str, session: SessionDep) -> Job:
    return get_job_or_404(session, job_id)


@router.post("/{job_id}/cancel", response_model=JobPublic, responses=problems(409))
def cancel_job(job_id: str, session: SessionDep) -> Job:
    """A queued job is cancelled at once; a running one stops at its next progress report."""
    job = get_job_or_404(session, job_id)
    if job.status in TERMINAL:
        raise Conflict(f"job {job_id!r} is already {job.status}")
    job.cancel_requested = True
    if job.status == "queued":
        job.status, job.finished_at = "cancelled", utcnow()
    session.flush()
    return job


@router.get("/{job_id}/curves.png", response_class=Response, responses=binary("image/png"))
def job_curves(job_id: str, session: SessionDep) -> Response:
    job = get_job_or_404(session, job_id)
    if job.kind not in TRAINING_KINDS:
        raise NotFound(f"job {job_id!r} is a {job.kind} job; only training jobs have curves")
    if not job.metrics.get("train_loss") and not irl_rows(job.metrics):
        raise NotFound(f"job {job_id!r} has no finished epoch (or IRL round) yet")
    png = render_curves(job.metrics, f"{job.kind} job {job_id[:8]} ({job.status})")
    return Response(png, media_type="image/png", headers={"Cache-Control": "no-store"})
