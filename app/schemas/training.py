"""Training-job request schema; ``config`` and ``options`` are documented per policy family and
algorithm by ``app.schemas.configs``, from the learning core's dataclasses."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

from app.schemas.configs import (
    TrainConfigSchema,
    config_field,
    documented_object,
    options_field,
    options_models,
    options_schema,
    training_examples,
)
from app.schemas.rewards import RewardRef
from learning.algos.registry import ALGORITHMS
from learning.train.config import PRESETS

POLICY_NAME = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,199}$"


OPTIONS: dict[str, type[BaseModel]] = options_models(ALGORITHMS)
"""The request model of each algorithm's options."""
TRAINING_EXAMPLES = training_examples(ALGORITHMS)
"""OpenAPI examples of the body: one per policy family, one per other algorithm."""


class TrainingJobCreate(BaseModel):
    dataset_id: str | None = Field(
        None, description="The demonstrations to learn from (every algorithm but rl, which takes none)."
    )
    policy_name: str = Field(pattern=POLICY_NAME)
    algorithm: Literal[tuple(ALGORITHMS)] = Field(  # type: ignore[valid-type]
        "bc", description="; ".join(f"{a.name}: {a.summary}" for a in ALGORITHMS.values())
    )
    preset: Literal[tuple(PRESETS)] | None = Field(  # type: ignore[valid-type]
        None, description="Starting sizes: " + ", ".join(PRESETS) + " (standard without one)."
    )
    env_id: str | None = None
    reward: RewardRef | None = Field(
        None, description="rl: the stored learned reward to train on (a version of an airl or gail job)."
    )
    config: documented_object(TrainConfigSchema) = config_field()  # type: ignore[valid-type]
    options: documented_object(options_schema(OPTIONS)) = options_field(OPTIONS)  # type: ignore[valid-type]
