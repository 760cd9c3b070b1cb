"""POST /v1/training-jobs: validate everything up front, then queue the job."""

from __future__ import annotations

from fastapi import APIRouter, Depends
from pydantic import ValidationError

from app.db.models import Dataset, Job
from app.deps import CeleryDep, SessionDep, require_space
from app.errors import InvalidInput
from app.schemas.job_params import TrainJobParams
from app.schemas.jobs import JobPublic
from app.schemas.training import OPTIONS, TrainingJobCreate
from app.services.datasets import get_dataset
from app.services.envs import require_env, require_expert
from app.services.jobs import submit_job
from learning.algos.registry import get_algorithm, options_for
from learning.models.registry import get_family
from learning.train.config import TrainConfig

router = APIRouter(tags=["jobs"])


def _check_algorithm(body: TrainingJobCreate, dataset: Dataset) -> str | None:
    """The env the job will use (if any), after checking it fits the algorithm's requirements
    (``learning.algos.registry``) and the data."""
    needs = get_algorithm(body.algorithm).requires
    action_type = dataset.action["type"]
    env_id = body.env_id or dataset.env_id
    if needs.actions == "required" and action_type == "none":
        raise InvalidInput(
            f"dataset {dataset.id} has no actions: use algorithm 'bco' with an env_id",
            errors=[{"loc": ["body", "algorithm"], "msg": f"{body.algorithm} needs actions"}],
        )
    if needs.actions == "none" and action_type != "none":
        raise InvalidInput(
            f"algorithm {body.algorithm!r} takes an observation-only dataset; dataset {dataset.id} "
            f"has {action_type} actions (train those with 'bc')",
            errors=[{"loc": ["body", "algorithm"], "msg": "needs a dataset without actions"}],
        )
    if needs.continuous_actions and action_type != "continuous":
        raise InvalidInput(
            f"algorithm {body.algorithm!r} needs continuous actions; dataset {dataset.id} has {action_type}",
            errors=[{"loc": ["body", "algorithm"], "msg": f"{body.algorithm} needs continuous actions"}],
        )
    if needs.env and not env_id:
        raise InvalidInput(
            f"algorithm {body.algorithm!r} needs an env_id to interact with",
            errors=[{"loc": ["body", "env_id"], "msg": "required"}],
        )
    if not needs.goals and dataset.goal_dims:
        raise InvalidInput(
            f"goal-conditioned datasets train with algorithm 'bc' only, not {body.algorithm!r}",
            errors=[{"loc": ["body", "algorithm"], "msg": "goal_dims need bc"}],
        )
    if needs.expert:
        require_expert(env_id)
    if env_id:
        require_env(
            env_id,
            observation_dim=dataset.observation_dim,
            action=None if action_type == "none" else dataset.action,
            images=dataset.images or {},
        )
    return env_id


def _check_mask(mask: tuple[int, ...], dataset: Dataset) -> None:
    """observation_mask must name existing, non-goal dims and leave some input (cameras count)."""
    dim = dataset.observation_dim
    if any(i >= dim for i in mask):
        problem = f"indices must be < {dim}, the dataset's observation_dim; got {list(mask)}"
    elif len(mask) == dim and not dataset.images:
        problem = "masks every observation dim; leave some input"
    elif set(mask) & set(dataset.goal_dims or ()):
        problem = f"must not drop the dataset's goal_dims {dataset.goal_dims}"
    else:
        return
    raise InvalidInput(
        f"observation_mask: {problem}",
        errors=[{"loc": ["body", "config", "observation_mask"], "msg": problem}],
    )


def _config_loc(message: str) -> list[str]:
    """The error location of a config ValueError, whose message starts with the field's name."""
    field = message.split(":", 1)[0].split(".", 1)[0]
    return ["body", "config", field] if field.isidentifier() else ["body", "config"]


@router.post(
    "/training-jobs", status_code=202, response_model=JobPublic, dependencies=[Depends(require_space)]
)
def create_training_job(body: TrainingJobCreate, session: SessionDep, celery: CeleryDep) -> Job:
    """Train a policy version from a dataset; watch it at /v1/jobs/{id}."""
    dataset = get_dataset(session, body.dataset_id)
    try:
        config = TrainConfig.from_dict(body.config, preset=body.preset)
        get_family(config.policy_type).check_actions(config.policy_type, dataset.action["type"])
    except ValueError as exc:
        raise InvalidInput(str(exc), errors=[{"loc": _config_loc(str(exc)), "msg": str(exc)}]) from None
    try:
        options = OPTIONS[body.algorithm].model_validate(body.options).model_dump()
    except ValidationError as exc:
        errors = [{"loc": ["body", "options", *e["loc"]], "msg": e["msg"]} for e in exc.errors()]
        where = "; ".join(f"options.{'.'.join(map(str, e['loc'][2:]))}: {e['msg']}" for e in errors)
        raise InvalidInput(f"invalid {body.algorithm} options: {where}", errors=errors) from None
    _check_mask(config.observation_mask, dataset)
    env_id = _check_algorithm(body, dataset)
    params = TrainJobParams(
        dataset_id=dataset.id,
        policy_name=body.policy_name,
        algorithm=body.algorithm,
        preset=body.preset,
        env_id=env_id,
        config=config,
        options=options_for(body.algorithm, options),
    )
    return submit_job(session=session, celery=celery, params=params)
