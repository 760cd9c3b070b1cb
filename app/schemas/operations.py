"""Schemas of the operations routes and of GET /v1/envs."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel

from app.schemas.datasets import ActionPublic


class Health(BaseModel):
    status: Literal["ok"]


class Ready(BaseModel):
    status: Literal["ready", "degraded"]
    """``degraded``: serving works, but a volume is below BCSERVE_MIN_FREE_MB or full, so
    uploads and new jobs are refused (507) until space is freed."""
    checks: dict[str, Literal["ok", "degraded"]]
    degraded: dict[str, str] = {}
    """Why each degraded check is, e.g. ``artifact_store``: the volume and its free space."""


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
