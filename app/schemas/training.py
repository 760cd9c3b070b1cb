"""Training-job request schema."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

POLICY_NAME = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,199}$"


class TrainingJobCreate(BaseModel):
    dataset_id: str
    policy_name: str = Field(pattern=POLICY_NAME)
    algorithm: Literal["bc", "bco", "dagger"] = "bc"
    preset: Literal["conservative", "standard", "aggressive"] | None = None
    env_id: str | None = None
    config: dict[str, Any] = Field(default_factory=dict)
    options: dict[str, Any] = Field(
        default_factory=dict,
        description="Algorithm options. dagger: iterations (5), episodes_per_iteration (10), "
        "beta (0.5, the expert's share decays as beta**i). bco: exploration_episodes (20), "
        "iterations (1, BCO(alpha) rounds).",
    )


class DaggerOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")

    iterations: int = Field(5, ge=1, le=50)
    episodes_per_iteration: int = Field(10, ge=1, le=1000)
    beta: float = Field(0.5, ge=0.0, le=1.0)


class BcoOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")

    exploration_episodes: int = Field(20, ge=1, le=10000)
    iterations: int = Field(1, ge=1, le=50)


class BcOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")


OPTIONS: dict[str, type[BaseModel]] = {"bc": BcOptions, "bco": BcoOptions, "dagger": DaggerOptions}
