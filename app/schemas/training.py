"""Training-job request schema."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, Field

POLICY_NAME = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,199}$"


class TrainingJobCreate(BaseModel):
    dataset_id: str
    policy_name: str = Field(pattern=POLICY_NAME)
    algorithm: Literal["bc", "bco", "dagger"] = "bc"
    preset: Literal["conservative", "standard", "aggressive"] | None = None
    env_id: str | None = None
    config: dict[str, Any] = Field(default_factory=dict)
    dagger: dict[str, Any] = Field(
        default_factory=dict,
        description="DAgger options: iterations, episodes_per_iteration, beta (expert mix).",
    )
