"""Assertions and set-up shared by the API tests."""

from __future__ import annotations

from typing import Any

from app.db.models import PolicyVersion
from app.db.registry import add_policy_version
from app.db.session import Transaction
from learning.algos.bc import train_bc
from learning.data.demonstrations import Demonstrations
from learning.serving.policy import Policy
from learning.train.config import TrainConfig


def assert_problem(response, status: int, *fragments: str) -> dict:
    """The response is a problem+json with ``status`` whose detail mentions ``fragments``."""
    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith("application/problem+json")
    body = response.json()
    assert {"type", "title", "status", "detail"} <= body.keys()
    assert body["status"] == status
    for fragment in fragments:
        assert fragment.lower() in (body["detail"] + str(body.get("errors", ""))).lower(), body
    return body


def register_version(
    app: Any, *, name: str, demos: Demonstrations, config: TrainConfig, goal_dims=(), **fields: Any
) -> tuple[Policy, PolicyVersion]:
    """Train a tiny policy in-process and register it as the next version of ``name``."""
    policy = train_bc(config, demos, goal_dims=goal_dims).policy
    weights, config_json = policy.to_files()
    store = app.state.store
    with Transaction(app.state.sessionmaker) as session:
        row = add_policy_version(
            session, policy_name=name, algorithm="bc", config=config.to_dict(),
            observation_dim=demos.observation_dim, action=policy.spec.action.to_dict(),
            goal_dims=list(goal_dims), ensemble_size=config.ensemble_size,
            weights_sha256=store.put_bytes(weights), config_sha256=store.put_bytes(config_json.encode()),
            metrics={}, **fields,
        )
    return policy, row
