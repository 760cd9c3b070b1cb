"""What a job row stores in ``params``: one model per job kind.

The routes build these (after their checks) and store ``to_json()``; the worker's handlers
parse the stored JSON with the same model. Rows stored by earlier versions still parse:
keys they lack take the defaults below, keys no longer used are ignored.
"""

from __future__ import annotations

from dataclasses import asdict
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PlainSerializer,
    PlainValidator,
    ValidationInfo,
    field_validator,
)

from app.schemas.evaluations import CollectCreate
from learning.algos.registry import ALGORITHMS, DEFAULT_ALGORITHM, get_algorithm, options_for
from learning.envs.chunk_execution import Execution
from learning.train.config import PRESETS, TrainConfig


class JobParams(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)

    @property
    def kind(self) -> str:
        raise NotImplementedError

    def to_json(self) -> dict[str, Any]:
        return self.model_dump(mode="json")


def _train_config(value: Any) -> TrainConfig:
    return value if isinstance(value, TrainConfig) else TrainConfig.from_dict(value)


StoredTrainConfig = Annotated[
    TrainConfig, PlainValidator(_train_config), PlainSerializer(lambda c: c.to_dict(), return_type=dict)
]
"""A ``TrainConfig``, stored as ``TrainConfig.to_dict()``."""


class TrainJobParams(JobParams):
    """A training job: the dataset (or the stored reward, for ``rl``), the policy to add a version
    to, how to train it."""

    dataset_id: str | None = None
    """None for algorithms that take no dataset (``rl``)."""
    policy_name: str
    algorithm: Literal[tuple(ALGORITHMS)] = DEFAULT_ALGORITHM  # type: ignore[valid-type]
    preset: Literal[tuple(PRESETS)] | None = None  # type: ignore[valid-type]
    env_id: str | None = None
    """The env the algorithm interacts with (required for those that do, checked at POST)."""
    config: StoredTrainConfig
    options: Annotated[Any, PlainSerializer(asdict, return_type=dict)] = Field(
        default_factory=dict, validate_default=True  # jobs stored before options: the defaults
    )
    """The algorithm's options dataclass (``learning.algos.registry``)."""
    reward_version_id: int | None = None
    """The policy version whose learned reward the algorithm trains on (``rl``)."""
    reward: dict[str, Any] | None = None
    """That version as the request named it, resolved: ``{"policy", "version"}`` (for people)."""

    @field_validator("options", mode="plain")
    @classmethod
    def _options(cls, value: Any, info: ValidationInfo) -> Any:
        values = value if isinstance(value, dict) else asdict(value)
        return options_for(info.data.get("algorithm", DEFAULT_ALGORITHM), values)

    @property
    def kind(self) -> str:
        return get_algorithm(self.algorithm).job_kind

    def to_json(self) -> dict[str, Any]:
        """As stored; jobs without a reward store no reward keys (as before ``rl``)."""
        out = super().to_json()
        for key in ("reward_version_id", "reward"):
            if out[key] is None:
                del out[key]
        return out


class EvaluateJobParams(JobParams):
    """An evaluation: which version to roll out, where, how often."""

    policy: str
    version: int
    policy_version_id: int
    env_id: str
    episodes: int
    seed: int
    max_steps: int | None = None
    execute_steps: int | None = None
    """Chunked policies: receding horizon (absent in jobs stored before policy families)."""
    temporal_ensemble: float | None = None
    """Chunked policies: ACT temporal ensembling weight (absent likewise)."""

    @property
    def kind(self) -> str:
        return "evaluate"

    def execution(self) -> Execution | None:
        """How a chunked policy executes its chunks; None: the policy's own default."""
        if self.execute_steps is None and self.temporal_ensemble is None:
            return None
        return Execution(self.execute_steps or 1, self.temporal_ensemble)


class CollectJobParams(CollectCreate, JobParams):
    """A collection of expert demonstrations: the request as the route accepted it."""

    @property
    def kind(self) -> str:
        return "collect"
