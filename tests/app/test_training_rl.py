"""``"algorithm": "rl"`` requests: no dataset, a stored learned reward, an env it fits."""

from __future__ import annotations

import pytest

from app.db.models import Job
from learning.data.demonstrations import ActionSpec
from learning.irl.reward import LearnedReward, RewardSpec
from tests.app.test_rewards import add_trained, make_reward
from tests.helpers import assert_problem

PENDULUM = ActionSpec("continuous", 1, None, [-2.0], [2.0])


def pendulum_reward() -> LearnedReward:
    return LearnedReward(RewardSpec(kind="airl", observation_dim=3, action=PENDULUM, hidden_dims=(8,),
                                    env_id="Pendulum-v1"))


@pytest.fixture
def rewards(client):
    """"pend" v1 has a Pendulum-v1 reward, "wide" v1 a 4-dim one, "bc" v1 none."""
    add_trained(client.app, "pend", pendulum_reward())
    add_trained(client.app, "wide", make_reward())
    add_trained(client.app, "bc", None)


def rl(client, **body):
    return client.post("/v1/training-jobs", json={
        "algorithm": "rl", "policy_name": "retrained", "env_id": "Pendulum-v1",
        "reward": {"policy": "pend"}, "options": {"env_steps": 1000}, **body,
    })


def job_count(client) -> int:
    with client.app.state.sessionmaker() as session:
        return session.query(Job).count()


class TestAccepted:
    def test_queues_a_job_on_the_resolved_reward_version(self, client, rewards):
        assert client.put("/v1/policies/pend/aliases/production", json={"version": 1}).status_code == 200
        for ref in ({"policy": "pend"}, {"policy": "pend", "version": 1},
                    {"policy": "pend", "version": "production"}):
            r = rl(client, reward=ref)
            assert r.status_code == 202, r.text
            params = r.json()["params"]
            assert params["algorithm"] == "rl" and params["dataset_id"] is None
            assert params["reward"] == {"policy": "pend", "version": 1}
            assert isinstance(params["reward_version_id"], int) and params["env_id"] == "Pendulum-v1"
            assert params["options"]["env_steps"] == 1000


class TestRejected:
    @pytest.mark.parametrize(
        ("body", "status", "loc", "fragments"),
        [
            ({"reward": None}, 422, ["body", "reward"], ("algorithm 'rl' needs reward",)),
            ({"dataset_id": "d"}, 422, ["body", "dataset_id"], ("takes no dataset_id",)),
            ({"env_id": None}, 422, ["body", "env_id"], ("needs an env_id",)),
            ({"reward": {"policy": "bc"}}, 422, ["body", "reward"], ("no learned reward", "algorithm bc")),
            ({"reward": {"policy": "wide"}}, 422, ["body", "env_id"],
             ("reward of policy 'wide' version 1", "have 4 dims but pendulum-v1 observations have 3")),
            ({"env_id": "CartPole-v1"}, 422, ["body", "env_id"], ("cartpole-v1",)),
            ({"env_id": "NoSuchEnv-v0"}, 422, ["body", "env_id"], ("nosuchenv",)),
            ({"options": {"env_steps": 10}}, 422, ["body", "options", "env_steps"], ("options.env_steps",)),
            ({"options": {"nope": 1}}, 422, ["body", "options", "nope"], ("nope",)),
            ({"config": {"observation_mask": [3]}}, 422, ["body", "config", "observation_mask"], ("< 3",)),
            ({"reward": {"policy": "nobody"}}, 404, None, ("nobody",)),
            ({"reward": {"policy": "pend", "version": 7}}, 404, None, ("no version 7",)),
            ({"reward": {"policy": "pend", "version": "staging"}}, 404, None, ("no alias 'staging'",)),
            ({"reward": {"policy": "pend", "extra": 1}}, 422, None, ("extra",)),
        ],
    )
    def test_refused_before_queueing(self, client, rewards, body, status, loc, fragments):
        problem = assert_problem(rl(client, **body), status, *fragments)
        if loc is not None:
            assert problem["errors"][0]["loc"] == loc
        assert job_count(client) == 0

    def test_a_dataset_algorithm_takes_no_reward(self, client, rewards):
        r = client.post("/v1/training-jobs", json={"dataset_id": "d", "policy_name": "p",
                                                   "reward": {"policy": "pend"}})
        assert assert_problem(r, 422, "takes no reward")["errors"][0]["loc"] == ["body", "reward"]


def test_an_rl_version_is_normalised_by_the_dataset_its_reward_was_learnt_from(client):
    """Evaluations of an rl version (no dataset of its own) take the expert return of the
    demonstrations behind its reward."""
    from app.db.models import Dataset, PolicyVersion
    from app.db.session import Transaction
    from app.services.policies import training_dataset
    from tests.app.test_training import make_dataset

    made = make_dataset(client, "demos", kind="continuous", obs_dim=3, act_dim=1)
    add_trained(client.app, "pend", pendulum_reward())
    with Transaction(client.app.state.sessionmaker) as session:
        learnt = session.query(PolicyVersion).filter_by(policy_name="pend").one()
        learnt.dataset_id = made["id"]  # as an airl job on that dataset stores it
    queued = rl(client).json()
    rl_version = add_trained(client.app, "retrained", None)
    with Transaction(client.app.state.sessionmaker) as session:
        version = session.get(PolicyVersion, rl_version.id)
        version.job_id = queued["id"]
        session.flush()
        dataset = training_dataset(session, version)
        assert isinstance(dataset, Dataset) and dataset.id == made["id"]
        version.job_id = None  # no job to follow: no dataset, as before
        assert training_dataset(session, version) is None
