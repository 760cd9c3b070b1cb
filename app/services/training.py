"""Training jobs: every check a request must pass before its job is queued (the dataset or the
stored reward, the algorithm's requirements, the config against the data), then the job."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from celery import Celery
from pydantic import ValidationError
from sqlalchemy.orm import Session

from app.db.models import Dataset, Job, PolicyVersion
from app.errors import InvalidInput
from app.schemas.job_params import TrainJobParams
from app.schemas.training import OPTIONS, TrainingJobCreate
from app.services.datasets import get_dataset
from app.services.envs import require_env, require_expert
from app.services.jobs import submit_job
from app.services.policies import get_version
from app.services.rewards import training_reward_spec
from app.storage import ArtifactStore
from learning.algos.jobs import Requirements
from learning.algos.registry import ALGORITHMS, DEFAULT_ALGORITHM, get_algorithm, options_for
from learning.models.registry import get_family
from learning.train.config import TrainConfig


def create_training_job(
    *, session: Session, celery: Celery, store: ArtifactStore, body: TrainingJobCreate
) -> Job:
    """Check ``body`` against the algorithm, its dataset or reward, and queue its job
    (``InvalidInput`` naming the field, ``NotFound`` for an unknown dataset or reward)."""
    try:
        options = OPTIONS[body.algorithm].model_validate(body.options).model_dump()
    except ValidationError as exc:
        errors = [{"loc": ["body", "options", *e["loc"]], "msg": e["msg"]} for e in exc.errors()]
        where = "; ".join(f"options.{'.'.join(map(str, e['loc'][2:]))}: {e['msg']}" for e in errors)
        raise InvalidInput(f"invalid {body.algorithm} options: {where}", errors=errors) from None
    needs = get_algorithm(body.algorithm).requires
    _check_sources(body, needs)
    dataset, spaces = None, None
    if body.dataset_id is not None:
        dataset = get_dataset(session, body.dataset_id)
        action_type = dataset.action["type"]
    else:
        spaces = _spaces_without_dataset(body, session, store)
        action_type = spaces.action["type"]
    try:
        config = TrainConfig.from_dict(body.config, preset=body.preset)
        get_family(config.policy_type).check_actions(config.policy_type, action_type)
    except ValueError as exc:
        raise InvalidInput(str(exc), errors=[{"loc": _config_loc(str(exc)), "msg": str(exc)}]) from None
    if dataset is not None:
        _check_mask(config.observation_mask, dataset)
        env_id = _check_algorithm(body, dataset)
    else:
        assert spaces is not None
        env_id = _check_without_dataset(body, needs, spaces, config.observation_mask)
    reward = spaces.reward_version if spaces else None
    params = TrainJobParams(
        dataset_id=None if dataset is None else dataset.id,
        reward_version_id=None if reward is None else reward.id,
        reward=None if reward is None else {"policy": reward.policy_name, "version": reward.version},
        policy_name=body.policy_name,
        algorithm=body.algorithm,
        preset=body.preset,
        env_id=env_id,
        config=config,
        options=options_for(body.algorithm, options),
    )
    return submit_job(session=session, celery=celery, params=params)


def _taking(needs: Callable[[Requirements], bool]) -> str:
    """The algorithms whose requirements pass ``needs``, quoted: 'bco' or 'bc' | ..."""
    return " | ".join(repr(a.name) for a in ALGORITHMS.values() if needs(a.requires))


def _check_algorithm(body: TrainingJobCreate, dataset: Dataset) -> str | None:
    """The env the job will use (if any), after checking it fits the algorithm's requirements
    (``learning.algos.registry``) and the data."""
    needs = get_algorithm(body.algorithm).requires
    action_type = dataset.action["type"]
    env_id = body.env_id or dataset.env_id
    if needs.actions == "required" and action_type == "none":
        raise InvalidInput(
            f"dataset {dataset.id} has no actions: use algorithm {_taking(lambda r: r.actions == 'none')} "
            "with an env_id",
            errors=[{"loc": ["body", "algorithm"], "msg": f"{body.algorithm} needs actions"}],
        )
    if needs.actions == "none" and action_type != "none":
        raise InvalidInput(
            f"algorithm {body.algorithm!r} takes an observation-only dataset; dataset {dataset.id} "
            f"has {action_type} actions (train those with {DEFAULT_ALGORITHM!r})",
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
            f"goal-conditioned datasets train with algorithm {_taking(lambda r: r.goals)} only, "
            f"not {body.algorithm!r}",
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


@dataclass(frozen=True)
class _Spaces:
    """What a job without a dataset trains for: its reward's spaces (else its env's)."""

    observation_dim: int
    action: dict[str, Any]
    reward_version: PolicyVersion | None = None


def _check_sources(body: TrainingJobCreate, needs: Requirements) -> None:
    """A dataset and a reward are sent exactly when the algorithm takes them."""
    for field, takes, sent in (("dataset_id", needs.dataset, body.dataset_id is not None),
                               ("reward", needs.reward, body.reward is not None)):
        if takes and not sent:
            problem = f"algorithm {body.algorithm!r} needs {field}"
        elif sent and not takes:
            problem = f"algorithm {body.algorithm!r} takes no {field}"
        else:
            continue
        raise InvalidInput(problem, errors=[{"loc": ["body", field], "msg": problem}])


def _spaces_without_dataset(body: TrainingJobCreate, session: Session, store: ArtifactStore) -> _Spaces:
    if not body.env_id:  # the spaces, and what the job interacts with
        raise InvalidInput(f"algorithm {body.algorithm!r} needs an env_id to interact with",
                           errors=[{"loc": ["body", "env_id"], "msg": "required"}])
    if body.reward is None:
        env = require_env(body.env_id)
        return _Spaces(env["observation"]["dim"], env["action"])
    version = get_version(session, body.reward.policy, body.reward.version)
    spec = training_reward_spec(store, version)
    return _Spaces(spec.observation_dim, spec.action.to_dict(), version)


def _check_without_dataset(
    body: TrainingJobCreate, needs: Requirements, spaces: _Spaces, mask: tuple[int, ...]
) -> str:
    """The env of a job without a dataset, once it fits the reward and the algorithm."""
    assert body.env_id
    if needs.continuous_actions and spaces.action["type"] != "continuous":
        kind = spaces.action["type"]
        problem = f"algorithm {body.algorithm!r} needs continuous actions; the reward's are {kind}"
        raise InvalidInput(problem, errors=[{"loc": ["body", "reward"], "msg": problem}])
    if needs.expert:
        require_expert(body.env_id)
    if any(i >= spaces.observation_dim for i in mask) or len(mask) >= spaces.observation_dim:
        problem = f"indices must be < {spaces.observation_dim} and leave some input; got {list(mask)}"
        raise InvalidInput(f"observation_mask: {problem}",
                           errors=[{"loc": ["body", "config", "observation_mask"], "msg": problem}])
    try:
        require_env(body.env_id, observation_dim=spaces.observation_dim, action=spaces.action)
    except InvalidInput as exc:
        version = spaces.reward_version
        if version is None:
            raise
        exc.detail = f"the reward of policy {version.policy_name!r} version {version.version}: {exc.detail}"
        raise
    return body.env_id


def _config_loc(message: str) -> list[str]:
    """The error location of a config ValueError, whose message starts with the field's name."""
    field = message.split(":", 1)[0].split(".", 1)[0]
    return ["body", "config", field] if field.isidentifier() else ["body", "config"]
