"""POST /v1/training-jobs: parse the body, let ``app.services.training`` check and queue it."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Body, Depends

from app.db.models import Job
from app.deps import CeleryDep, SessionDep, StoreDep, require_space
from app.schemas.jobs import JobPublic
from app.schemas.training import TRAINING_EXAMPLES, TrainingJobCreate
from app.services.training import create_training_job as create

router = APIRouter(tags=["jobs"])


@router.post(
    "/training-jobs", status_code=202, response_model=JobPublic, dependencies=[Depends(require_space)]
)
def create_training_job(
    body: Annotated[TrainingJobCreate, Body(openapi_examples=TRAINING_EXAMPLES)],
    session: SessionDep,
    celery: CeleryDep,
    store: StoreDep,
) -> Job:
    """Train a policy version from a dataset (``rl``: on a stored learned reward, in ``env_id``);
    watch it at /v1/jobs/{id}."""
    return create(session=session, celery=celery, store=store, body=body)
