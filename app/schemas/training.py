"""Training-job request schema."""

from __future__ import annotations

from dataclasses import fields
from typing import Any, Literal, get_type_hints

from pydantic import BaseModel, ConfigDict, Field, create_model

from app.schemas.rewards import RewardRef
from app.schemas.configs import (
    CONFIG_DESCRIPTION,
    TrainConfigSchema,
    documented_object,
    options_field,
    options_models,
    options_schema,
)
from learning.algos.registry import ALGORITHMS

POLICY_NAME = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,199}$"


def options_model(options: type) -> type[BaseModel]:
    """The pydantic model of a ``learning.algos.options`` class: its fields, defaults and
    bounds, unknown keys refused."""
    hints = get_type_hints(options)
    return create_model(
        options.__name__,
        __config__=ConfigDict(extra="forbid"),
        **{f.name: (hints[f.name], Field(f.default, ge=f.metadata["ge"], le=f.metadata["le"]))
           for f in fields(options)},
    )  # type: ignore[call-overload]


def _described(algorithm: str, options: type) -> str:
    described = [f"{f.name} ({f.default}, {f.metadata['ge']}..{f.metadata['le']})" for f in fields(options)]
    return f"{algorithm}: {', '.join(described) or 'none'}"


OPTIONS: dict[str, type[BaseModel]] = options_models(ALGORITHMS)
"""The request model of each algorithm's options."""


class TrainingJobCreate(BaseModel):
    dataset_id: str | None = Field(
        None, description="The demonstrations to learn from (every algorithm but rl, which takes none)."
    )
    policy_name: str = Field(pattern=POLICY_NAME)
    algorithm: Literal[tuple(ALGORITHMS)] = Field(  # type: ignore[valid-type]
        "bc", description="; ".join(f"{a.name}: {a.summary}" for a in ALGORITHMS.values())
    )
    preset: Literal["conservative", "standard", "aggressive"] | None = None
    env_id: str | None = None
    reward: RewardRef | None = Field(
        None, description="rl: the stored learned reward to train on (a version of an airl or gail job)."
    )
    config: documented_object(TrainConfigSchema) = Field(  # type: ignore[valid-type]
        default_factory=dict, description=CONFIG_DESCRIPTION
    )
    options: documented_object(options_schema(OPTIONS)) = options_field(OPTIONS)  # type: ignore[valid-type]
