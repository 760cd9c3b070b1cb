"""Evaluation and collection jobs: the checks a request must pass (episode limit, the env against
the policy or its expert, chunk execution against the policy), then the job."""

from __future__ import annotations

from celery import Celery
from sqlalchemy.orm import Session

from app.db.models import Job
from app.errors import InvalidInput
from app.schemas.evaluations import CollectCreate, EvaluationCreate
from app.schemas.job_params import CollectJobParams, EvaluateJobParams
from app.services.envs import require_env, require_expert
from app.services.jobs import submit_job
from app.services.policies import get_version, policy_cameras, training_dataset
from app.storage import ArtifactStore
from learning.spec import DEFAULT_POLICY_TYPE


def create_evaluation(
    *, session: Session, celery: Celery, store: ArtifactStore, body: EvaluationCreate, max_episodes: int
) -> Job:
    """Queue rollouts of a policy version in its (or the request's) environment."""
    _check_episodes(body.episodes, max_episodes)
    version = get_version(session, body.policy, body.version)
    dataset = training_dataset(session, version)
    env_id = body.env_id or version.env_id or (dataset.env_id if dataset else None)
    if not env_id:
        raise InvalidInput(
            f"policy {version.policy_name!r} v{version.version} has no environment: send env_id",
            errors=[{"loc": ["body", "env_id"], "msg": "required for this policy"}],
        )
    cameras = policy_cameras(store, version.config_sha256) or None  # state only: may act in a pixel env
    require_env(env_id, observation_dim=version.observation_dim, action=version.action, images=cameras)
    _check_execution(body, version.config or {})
    params = EvaluateJobParams(
        policy=version.policy_name,
        version=version.version,
        policy_version_id=version.id,
        env_id=env_id,
        episodes=body.episodes,
        seed=body.seed,
        max_steps=body.max_steps,
        execute_steps=body.execute_steps,
        temporal_ensemble=body.temporal_ensemble,
    )
    return submit_job(session=session, celery=celery, params=params)


def collect_demonstrations(
    *, session: Session, celery: Celery, body: CollectCreate, max_episodes: int
) -> Job:
    """Queue a collection of built-in expert demonstrations as a new dataset."""
    _check_episodes(body.episodes, max_episodes)
    require_env(body.env_id)
    require_expert(body.env_id)
    params = CollectJobParams.model_validate(body.model_dump())
    return submit_job(session=session, celery=celery, params=params)


def _check_episodes(episodes: int, limit: int) -> None:
    if episodes > limit:
        raise InvalidInput(
            f"episodes={episodes} is above the limit of {limit} (BCSERVE_MAX_EVAL_EPISODES)",
            errors=[{"loc": ["body", "episodes"], "msg": f"at most {limit}"}],
        )


def _check_execution(body: EvaluationCreate, config: dict) -> None:
    """execute_steps / temporal_ensemble must fit the version's chunk size (1 for single-step ones)."""
    if body.execute_steps is None and body.temporal_ensemble is None:
        return
    chunk = int(config.get("chunk_size") or config.get("horizon") or 1)
    field = "execute_steps" if body.execute_steps is not None else "temporal_ensemble"
    if chunk == 1 or (body.execute_steps or 1) > chunk:
        problem = (
            f"policy_type {config.get('policy_type', DEFAULT_POLICY_TYPE)!r} predicts one action per step"
            if chunk == 1
            else f"must be at most the policy's chunk of {chunk} actions"
        )
        raise InvalidInput(f"{field}: {problem}", errors=[{"loc": ["body", field], "msg": problem}])
