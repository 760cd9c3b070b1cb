"""POST /v1/rewards: a stored learned reward's value for rows of states (and actions)."""

from __future__ import annotations

from fastapi import APIRouter, Request

from app.deps import SessionDep
from app.openapi import problems
from app.schemas.rewards import RewardsRequest, RewardsResponse
from app.services.policies import get_version
from app.services.rewards import score_rows
from app.services.serving import check_batch

router = APIRouter(tags=["predict"])


@router.post(
    "/rewards",
    response_model=RewardsResponse,
    response_model_exclude_none=True,
    responses=problems(
        404, 422, s404="Unknown policy, version or alias, or a version without a learned reward",
        s422="Bad rows (named with their index), missing actions, batch over the limit",
    ),
)
def score_rewards(body: RewardsRequest, request: Request, session: SessionDep) -> dict:
    """One reward per row (``version`` as in /v1/predict); ``shaped`` too when
    ``next_observations`` are sent to an AIRL reward. Read keys may call it."""
    check_batch(request.app.state, len(body.observations))
    version = get_version(session, body.policy, body.version)
    reward = request.app.state.reward_cache.get(version)
    scores = score_rows(reward, body.observations, body.actions, body.next_observations)
    return {"policy": version.policy_name, "version": version.version,
            **{k: v.tolist() for k, v in scores.items()}}
