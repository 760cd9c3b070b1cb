"""Schemas of the operations routes and of GET /v1/envs."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel

from app.schemas.datasets import ActionPublic


class Health(BaseModel):
    status: Literal["ok"]


class Ready(BaseModel):
    status: Literal["ready"]
    checks: dict[str, Literal["ok"]]


class ObservationSpace(BaseModel):
    dim: int
    low: list[float | None] | None
    """Per-dimension bounds, None for an infinite entry; None when all are infinite."""
    high: list[float | None] | None


class EnvPublic(BaseModel):
    id: str
    observation: ObservationSpace
    action: ActionPublic
    max_episode_steps: int | None
    has_expert: bool
    success_rule: str | None
    images: dict[str, list[int]] = {}
    """Camera -> frame shape [H, W, C] of a pixel env (``observation`` is then its state)."""
