"""Evaluation and collection request schemas."""

from __future__ import annotations

from pydantic import BaseModel, Field

from app.schemas.configs import execution_field

INT32_MAX = 2**31 - 1
"""Seeds are stored in INTEGER columns."""


class EvaluationCreate(BaseModel):
    policy: str
    version: int | str | None = None
    env_id: str | None = None
    episodes: int = Field(20, ge=1)
    seed: int = Field(0, ge=0, le=INT32_MAX)
    max_steps: int | None = Field(None, ge=1)
    execute_steps: int | None = execution_field("execute_steps")
    temporal_ensemble: float | None = execution_field("temporal_ensemble")


class CollectCreate(BaseModel):
    name: str = Field(min_length=1, max_length=200)
    env_id: str
    episodes: int = Field(20, ge=1)
    seed: int = Field(0, ge=0, le=INT32_MAX)
    max_steps: int | None = Field(None, ge=1)
