"""Environments, evaluation rollouts of policy versions, and expert demonstration collection:
parse, call ``app.services.evaluations``, answer."""

from __future__ import annotations

from fastapi import APIRouter, Depends
from starlette.concurrency import run_in_threadpool

from app.db.models import Job
from app.deps import CeleryDep, SessionDep, SettingsDep, StoreDep, require_space
from app.schemas.evaluations import CollectCreate, EvaluationCreate
from app.schemas.jobs import JobPublic
from app.schemas.operations import EnvPublic
from app.services import evaluations
from learning.envs.registry import list_envs

router = APIRouter(tags=["evaluation"])


@router.get("/envs", response_model=list[EnvPublic])
async def get_envs() -> list[dict]:
    """Supported environments, their spaces, and whether a built-in expert exists."""
    return await run_in_threadpool(list_envs)


@router.post(
    "/evaluations", status_code=202, response_model=JobPublic, dependencies=[Depends(require_space)]
)
def create_evaluation(
    body: EvaluationCreate, session: SessionDep, celery: CeleryDep, settings: SettingsDep, store: StoreDep
) -> Job:
    """Roll a policy version out in its environment; the result lands in the job."""
    return evaluations.create_evaluation(
        session=session, celery=celery, store=store, body=body, max_episodes=settings.max_eval_episodes
    )


@router.post(
    "/datasets/collect", status_code=202, response_model=JobPublic, tags=["datasets"],
    dependencies=[Depends(require_space)],
)
def collect_dataset(
    body: CollectCreate, session: SessionDep, celery: CeleryDep, settings: SettingsDep
) -> Job:
    """Record built-in expert demonstrations (with rewards) as a new dataset."""
    return evaluations.collect_demonstrations(
        session=session, celery=celery, body=body, max_episodes=settings.max_eval_episodes
    )
