"""Learned rewards over HTTP: stored with a version (as the worker stores them), summarised,
downloaded and scored; on real rewards (initialised networks) and real stores and databases."""

from __future__ import annotations

import json

import numpy as np
import pytest
from safetensors import safe_open

from app.db.models import PolicyVersion
from app.db.session import Transaction
from app.schemas.job_params import TrainJobParams
from app.services.artifacts import users_of
from app.services.policies import add_trained_version
from app.services.rewards import CONFIG_METADATA_KEY
from learning.algos.bc import train_bc
from learning.data.demonstrations import ActionSpec
from learning.irl.reward import LearnedReward, RewardSpec
from learning.train.config import TrainConfig
from tests.app.test_policies import demos
from tests.helpers import assert_problem

ACTION = ActionSpec("continuous", 2, None, [-5.0, -5.0], [5.0, 5.0])
OBS = [[0.5, -0.2, 0.1, 0.0], [1.0, 2.0, -1.0, 0.3], [0.0, 0.0, 0.0, 0.0]]
ACTS = [[0.1, -0.3], [4.0, -4.0], [0.0, 0.0]]


def make_reward(kind: str = "airl", state_only: bool = True, seed: int = 0) -> LearnedReward:
    import torch

    torch.manual_seed(seed)
    spec = RewardSpec(kind=kind, observation_dim=4, action=ACTION, state_only=state_only,
                      hidden_dims=(8, 8), env_id="bcserve/PointMass-v0")
    return LearnedReward(spec)


def add_trained(app, name: str, reward: LearnedReward | None) -> PolicyVersion:
    """A tiny policy (and reward) stored through ``add_trained_version``, as the worker does."""
    config = TrainConfig(hidden_dims=(8,), epochs=1)
    policy = train_bc(config, demos("continuous", n=100)).policy
    params = TrainJobParams(policy_name=name, config=config)
    with Transaction(app.state.sessionmaker) as session:
        return add_trained_version(session, store=app.state.store, params=params, job_id=None,
                                   dataset=None, policy=policy, metrics={}, reward=reward)


@pytest.fixture
def with_reward(client):
    """Version 1 of "irl" carries an AIRL state-only reward; "bc" v1 has none."""
    reward = make_reward()
    add_trained(client.app, "irl", reward)
    add_trained(client.app, "bc", None)
    return reward


class TestStoredReward:
    def test_version_says_whether_it_has_a_reward(self, client, with_reward):
        one = client.get("/v1/policies/irl/versions/1").json()
        assert one["reward"] == {"kind": "airl", "state_only": True, "observation_dim": 4,
                                 "action": ACTION.to_dict(), "env_id": "bcserve/PointMass-v0",
                                 "shaped": True}
        assert one["dataset_id"] is None and one["observation_dim"] == 4  # from the policy spec
        assert client.get("/v1/policies/bc/versions/1").json()["reward"] is None

    def test_reward_files_are_artifacts_of_the_version(self, client, with_reward):
        with client.app.state.sessionmaker() as session:
            row = session.query(PolicyVersion).filter_by(policy_name="irl").one()
            assert users_of(session, row.reward_weights_sha256) == ["policy irl v1 (reward_weights)"]
            assert users_of(session, row.reward_config_sha256) == ["policy irl v1 (reward_config)"]

    def test_download_rebuilds_the_same_reward(self, client, with_reward, tmp_path):
        r = client.get("/v1/policies/irl/versions/1/reward")
        assert r.status_code == 200 and r.headers["content-type"] == "application/octet-stream"
        assert "irl-v1-reward.safetensors" in r.headers["content-disposition"]
        path = tmp_path / "r.safetensors"
        path.write_bytes(r.content)
        with safe_open(str(path), "np") as f:
            config = f.metadata()[CONFIG_METADATA_KEY]
        spec = client.get("/v1/policies/irl/versions/1/reward?format=json").json()
        assert json.loads(config) == spec and spec["kind"] == "airl"
        loaded = LearnedReward.from_files(r.content, config)
        np.testing.assert_array_equal(loaded.score(OBS)["rewards"], with_reward.score(OBS)["rewards"])

    def test_download_errors(self, client, with_reward):
        assert_problem(client.get("/v1/policies/bc/versions/1/reward"), 404, "no learned reward", "bc")
        assert_problem(client.get("/v1/policies/irl/versions/2/reward"), 404, "no version 2")
        assert_problem(client.get("/v1/policies/nope/versions/1/reward"), 404, "nope")
        assert_problem(client.get("/v1/policies/irl/versions/1/reward?format=pt"), 422, "format")


class TestScore:
    def test_scores_match_the_reward_in_process(self, client, with_reward):
        r = client.post("/v1/rewards", json={"policy": "irl", "observations": OBS})
        assert r.status_code == 200, r.text
        body = r.json()
        assert body.keys() == {"policy", "version", "rewards"} and body["version"] == 1
        np.testing.assert_allclose(body["rewards"], with_reward.score(OBS)["rewards"], rtol=1e-6)

    def test_shaped_with_next_observations(self, client, with_reward):
        nxt = OBS[1:] + OBS[:1]
        body = client.post("/v1/rewards", json={"policy": "irl", "version": 1, "observations": OBS,
                                                "actions": ACTS, "next_observations": nxt}).json()
        expected = with_reward.score(OBS, ACTS, nxt)
        np.testing.assert_allclose(body["shaped"], expected["shaped"], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(body["rewards"], expected["rewards"], rtol=1e-6)

    def test_version_by_alias_and_default_production(self, client):
        add_trained(client.app, "irl", make_reward(seed=0))
        add_trained(client.app, "irl", make_reward(seed=1))
        latest = client.post("/v1/rewards", json={"policy": "irl", "observations": OBS}).json()
        assert latest["version"] == 2
        assert client.put("/v1/policies/irl/aliases/production", json={"version": 1}).status_code == 200
        default = client.post("/v1/rewards", json={"policy": "irl", "observations": OBS}).json()
        named = client.post("/v1/rewards", json={"policy": "irl", "version": "production",
                                                 "observations": OBS}).json()
        assert default["version"] == named["version"] == 1
        assert default["rewards"] != latest["rewards"]

    def test_action_reward_needs_actions(self, client):
        reward = make_reward("gail", state_only=False)
        add_trained(client.app, "gail", reward)
        ask = {"policy": "gail", "observations": OBS}
        assert_problem(client.post("/v1/rewards", json=ask), 422, "actions", "depends on actions")
        body = client.post("/v1/rewards", json={**ask, "actions": ACTS, "next_observations": OBS}).json()
        np.testing.assert_allclose(body["rewards"], reward.score(OBS, ACTS)["rewards"], rtol=1e-6)
        assert "shaped" not in body  # GAIL has no shaping term

    @pytest.mark.parametrize(
        ("change", "fragments"),
        [
            ({"observations": [[0.0] * 4, [0.0] * 3]}, ("observations[1]", "expected 4 numbers, got 3")),
            ({"observations": []}, ("observations", "at least one row")),
            ({"actions": [[0.0, 0.0]]}, ("actions", "1 rows for 3 observations")),
            ({"actions": [[0.0, 0.0], [0.0], [0.0, 0.0]]}, ("actions[1]", "expected 2 numbers")),
            ({"next_observations": [[0.0] * 4, [0.0] * 4, [0.0] * 5]}, ("next_observations[2]", "got 5")),
            ({"observations": [["a", 1, 2, 3]]}, ("observations",)),
            ({"extra": 1}, ("extra",)),
        ],
    )
    def test_bad_rows_name_the_field_and_row(self, client, with_reward, change, fragments):
        r = client.post("/v1/rewards", json={"policy": "irl", "observations": OBS, **change})
        assert_problem(r, 422, *fragments)

    def test_nan_is_refused(self, client, with_reward):
        body = '{"policy": "irl", "observations": [[0, 0, 0, 0], [0, NaN, 0, 0]]}'
        r = client.post("/v1/rewards", content=body, headers={"Content-Type": "application/json"})
        assert_problem(r, 422, "observations[1]", "NaN")

    def test_unknown_policy_version_and_no_reward(self, client, with_reward):
        ask = {"observations": OBS}
        assert_problem(client.post("/v1/rewards", json={"policy": "nope", **ask}), 404, "nope")
        assert_problem(client.post("/v1/rewards", json={"policy": "irl", "version": 9, **ask}), 404, "9")
        unknown_alias = client.post("/v1/rewards", json={"policy": "irl", "version": "x", **ask})
        assert_problem(unknown_alias, 404, "alias")
        assert_problem(client.post("/v1/rewards", json={"policy": "bc", **ask}), 404, "no learned reward")

    def test_batch_limit(self, app_factory):
        from fastapi.testclient import TestClient

        with TestClient(app_factory(max_predict_batch=2)) as client:
            add_trained(client.app, "irl", make_reward())
            r = client.post("/v1/rewards", json={"policy": "irl", "observations": OBS})
            assert_problem(r, 422, "batch limit")

    def test_read_keys_may_score_but_need_a_key(self, app_factory):
        from fastapi.testclient import TestClient

        with TestClient(app_factory(api_keys="adminkey:admin,readkey:read")) as keyed:
            add_trained(keyed.app, "irl", make_reward())
            ask = {"policy": "irl", "observations": OBS}
            assert_problem(keyed.post("/v1/rewards", json=ask), 401)
            r = keyed.post("/v1/rewards", json=ask, headers={"Authorization": "Bearer readkey"})
            assert r.status_code == 200 and len(r.json()["rewards"]) == 3
            r = keyed.get("/v1/policies/irl/versions/1/reward", headers={"Authorization": "Bearer readkey"})
            assert r.status_code == 200

    def test_missing_reward_file_is_a_503_naming_it(self, client, with_reward):
        with client.app.state.sessionmaker() as session:
            row = session.query(PolicyVersion).filter_by(policy_name="irl").one()
            client.app.state.store.delete(row.reward_weights_sha256)
        r = client.post("/v1/rewards", json={"policy": "irl", "observations": OBS})
        assert_problem(r, 503, "learned reward of policy 'irl' version 1", "missing")


def test_numbers_beyond_float32_are_refused_by_row(client, with_reward):
    r = client.post("/v1/rewards", json={"policy": "irl", "observations": [[0.0] * 4, [1e300, 0, 0, 0]]})
    assert_problem(r, 422, "observations[1]", "beyond float32")


def test_fsck_counts_reward_files_as_referenced_and_names_a_missing_one(client, with_reward):
    from app.services.fsck import fsck

    store = client.app.state.store
    with client.app.state.sessionmaker() as session:
        clean = fsck(session, store, min_age_s=0)
        # the two versions share their (same-seed) policy files: 2 of them, and the reward's 2
        assert clean.clean and clean.orphans == [] and clean.checked == 4
        row = session.query(PolicyVersion).filter_by(policy_name="irl").one()
        store.delete(row.reward_config_sha256)
        report = fsck(session, store, min_age_s=0)
    assert report.missing == [f"{row.reward_config_sha256}  policy irl v1 (reward_config)"]
