"""The predict path shared by ``/v1/predict`` and the Open Inference Protocol's ``/v2`` infer."""

from __future__ import annotations

import inspect
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from app.db.models import PolicyVersion
from app.errors import InvalidInput
from app.services.policies import resolve_version
from learning.models.base import Prediction
from learning.serving.policy import Policy


def served_policy(state: Any, name: str, version: int | str | None) -> tuple[int, Policy]:
    """(version number, loaded policy) that a predict call names; read on every call."""
    with state.connect() as conn:
        version_id, number = resolve_version(conn, name, version)

        def row() -> PolicyVersion:  # a cache miss: the version's row, on the same connection
            with Session(bind=conn) as session:
                return session.get_one(PolicyVersion, version_id)

        return number, state.policy_cache.get_by_id(version_id, row)


def check_batch(state: Any, rows: int) -> None:
    limit = state.settings.max_predict_batch
    if rows > limit:
        raise InvalidInput(
            f"{rows} observations exceed the batch limit of {limit} (BCSERVE_MAX_PREDICT_BATCH)"
        )


_PARAMETERS: dict[type, frozenset[str]] = {}


def _parameters(cls: type[Policy]) -> frozenset[str]:
    """The keyword inputs ``cls.predict`` takes (``inspect.signature`` costs ~20 us a call)."""
    if cls not in _PARAMETERS:
        _PARAMETERS[cls] = frozenset(inspect.signature(cls.predict).parameters)
    return _PARAMETERS[cls]


def run_predict(
    policy: Policy, observations: np.ndarray, goals: np.ndarray | None, **extra: Any
) -> Prediction:
    """``policy.predict``; its ValueErrors (shapes, NaN, unused inputs) become a 4xx naming the input."""
    extra = {k: v for k, v in extra.items() if v is not None}
    if extra:
        unused = sorted(set(extra) - _parameters(type(policy)))
        if unused:
            raise InvalidInput(f"{', '.join(unused)}: this policy does not take it")
    try:
        return policy.predict(observations, goals, **extra)
    except ValueError as exc:
        raise InvalidInput(str(exc)) from None
