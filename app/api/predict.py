"""POST /v1/predict: actions (and ensemble uncertainty) for one or many observations."""

from __future__ import annotations

import json

import numpy as np
from fastapi import APIRouter, Request
from fastapi.responses import Response

from app.deps import SessionDep, SettingsDep
from app.errors import InvalidInput
from app.schemas.policies import PredictRequest
from app.services.policies import get_version

router = APIRouter(tags=["predict"])


def _as_batch(single, batch, field: str) -> tuple[np.ndarray | None, bool]:  # type: ignore[no-untyped-def]
    if single is not None and batch is not None:
        raise InvalidInput(f"send either '{field}' or '{field}s', not both")
    if single is None and batch is None:
        return None, False
    rows = [single] if single is not None else batch
    try:
        array = np.asarray(rows, dtype=np.float32)
    except ValueError:
        raise InvalidInput(f"'{field}s' rows must all have the same length") from None
    return array, single is not None


def _uncertainty(prediction, i: int | None) -> dict:  # type: ignore[no-untyped-def]
    pick = (lambda a: a[0]) if i == 0 else (lambda a: a)
    if prediction.probabilities is not None:
        return {
            "probabilities": pick(prediction.probabilities).tolist(),
            "entropy": pick(prediction.entropy).tolist(),
            "agreement": pick(prediction.agreement).tolist(),
        }
    return {"std": pick(prediction.std).tolist()}


@router.post("/predict")
def predict(body: PredictRequest, request: Request, session: SessionDep, settings: SettingsDep):  # type: ignore[no-untyped-def]
    """Ensembles answer from one batched forward pass over all members."""
    observations, single = _as_batch(body.observation, body.observations, "observation")
    if observations is None:
        raise InvalidInput("send 'observation' (one) or 'observations' (a batch)")
    if len(observations) > settings.max_predict_batch:
        raise InvalidInput(
            f"{len(observations)} observations exceed the batch limit of "
            f"{settings.max_predict_batch} (BCSERVE_MAX_PREDICT_BATCH)"
        )
    goals, _ = _as_batch(body.goal, body.goals, "goal")
    version = get_version(session, body.policy, body.version)
    policy = request.app.state.policy_cache.get(version)
    try:
        prediction = policy.predict(observations, goals)
    except ValueError as exc:
        raise InvalidInput(str(exc)) from None
    out: dict = {"policy": version.policy_name, "version": version.version}
    actions = prediction.actions
    out["action" if single else "actions"] = (actions[0] if single else actions).tolist()
    wants = body.return_uncertainty
    if wants or (wants is None and policy.spec.ensemble_size > 1):
        out["uncertainty"] = _uncertainty(prediction, 0 if single else None)
    return Response(json.dumps(out), media_type="application/json")
