"""Learned-reward schemas: a version's ``reward`` summary and ``POST /v1/rewards``."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field


class RewardSummary(BaseModel):
    """A version's learned reward (AIRL/GAIL); every field null when its stored spec cannot be read."""

    kind: str | None = Field(description="airl or gail.")
    state_only: bool | None = Field(description="The reward depends on the state alone (no actions needed).")
    observation_dim: int | None
    action: dict[str, Any] | None
    env_id: str | None = Field(description="The env it was learnt in.")
    shaped: bool | None = Field(
        description="Scoring with next_observations also answers AIRL's shaped reward f(s, a, s')."
    )


REWARDS_EXAMPLE: dict[str, Any] = {
    "policy": "pendulum-airl", "observations": [[1.0, 0.0, 0.1], [0.0, 1.0, -2.0]],
}


class RewardsRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [REWARDS_EXAMPLE]})

    policy: str = Field(description="Policy name.")
    version: int | str | None = Field(
        default=None, description="A version number or an alias; default production, else latest."
    )
    observations: list[list[float]] = Field(description="States to score, (N, obs_dim).")
    actions: list[list[float]] | None = Field(
        default=None, description="One action per row, (N, act_dim); needed unless the reward is state-only."
    )
    next_observations: list[list[float]] | None = Field(
        default=None, description="Next states, (N, obs_dim): adds AIRL's shaped reward as 'shaped'."
    )


class RewardsResponse(BaseModel):
    policy: str
    version: int
    rewards: list[float] = Field(description="The learned reward of each row.")
    shaped: list[float] | None = Field(
        default=None, description="AIRL's f(s, a, s') per row, when next_observations were sent."
    )


class RewardRef(BaseModel):
    """A stored learned reward: the policy version that carries it."""

    model_config = ConfigDict(extra="forbid")

    policy: str = Field(description="Policy name.")
    version: int | str | None = Field(
        default=None, description="A version number or an alias; default production, else latest."
    )
