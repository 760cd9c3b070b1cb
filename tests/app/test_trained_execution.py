"""A trained chunked version's config says the execution its spec stores: the default chosen at
the end of training where the request left it null (``learning.train.execution``), which
``RemotePolicy`` and the dashboard read from the version."""

from __future__ import annotations

import numpy as np

from app.db.session import Transaction
from app.schemas.job_params import TrainJobParams
from app.services.policies import add_trained_version
from learning.algos.bc import train_bc
from learning.train.config import TrainConfig
from tests.app.test_policies import demos

SMALL_ACT = {"policy_type": "act", "chunk_size": 4, "d_model": 16, "feedforward_dim": 32, "hidden_dims": [16]}


def add_trained(app, name: str, config: TrainConfig, noisy: bool):
    data = demos("continuous", n=400)
    if noisy:  # actions the state does not tell: smoothed chunks are chosen
        data.actions[:] = np.random.default_rng(3).uniform(-1, 1, data.actions.shape)
    policy = train_bc(config, data).policy
    params = TrainJobParams(policy_name=name, config=config)
    with Transaction(app.state.sessionmaker) as session:
        add_trained_version(session, store=app.state.store, params=params, job_id=None,
                            dataset=None, policy=policy, metrics={})
    return policy


def test_the_version_config_has_the_chosen_execution(client):
    config = TrainConfig.from_dict({**SMALL_ACT, "max_steps": 60})
    assert config.family_options.execute_steps is None  # the request left it to training
    policy = add_trained(client.app, "chosen", config, noisy=True)
    stored = client.get("/v1/policies/chosen/versions/1").json()["config"]
    assert (stored["execute_steps"], stored["temporal_ensemble"]) == (1, 0.01)
    assert {k: policy.spec.options[k] for k in ("execute_steps", "temporal_ensemble")} == {
        "execute_steps": 1, "temporal_ensemble": 0.01}


def test_the_requests_execution_is_kept(client):
    config = TrainConfig.from_dict({**SMALL_ACT, "max_steps": 60, "execute_steps": 3})
    add_trained(client.app, "asked", config, noisy=True)
    stored = client.get("/v1/policies/asked/versions/1").json()["config"]
    assert (stored["execute_steps"], stored["temporal_ensemble"]) == (3, None)
