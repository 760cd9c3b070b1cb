"""Policy, version, alias and predict schemas."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

ALIAS = r"^[A-Za-z][A-Za-z0-9_-]{0,63}$"


class PolicyPublic(BaseModel):
    name: str
    latest_version: int | None
    aliases: dict[str, int]


class PolicyVersionPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    policy: str
    version: int
    created_at: datetime
    job_id: str | None
    dataset_id: str | None
    algorithm: str
    config: dict[str, Any]
    observation_dim: int
    action: dict[str, Any]
    goal_dims: list[int]
    ensemble_size: int
    env_id: str | None
    metrics: dict[str, Any]
    evaluations: list[dict[str, Any]]


class AliasUpdate(BaseModel):
    version: int = Field(ge=1)


class AliasPublic(BaseModel):
    policy: str
    alias: str
    version: int


class PredictRequest(BaseModel):
    policy: str
    version: int | str | None = Field(
        default=None, description="A version number or an alias; default production, else latest."
    )
    observation: list[float] | None = None
    observations: list[list[float]] | None = None
    goal: list[float] | None = None
    goals: list[list[float]] | None = None
    return_uncertainty: bool | None = Field(
        default=None, description="Default: true for ensembles, false for single policies."
    )
