"""GET /v1/envs, POST /v1/evaluations and POST /v1/datasets/collect: what is accepted, what is not."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from app.db.models import Dataset, Job
from learning.data.demonstrations import ActionSpec, Demonstrations
from learning.train.config import TrainConfig
from tests.helpers import assert_problem, register_version

BUILT_IN_EXPERTS = ("CartPole-v1", "Pendulum-v1", "InvertedPendulum-v5", "Reacher-v5")
TINY = TrainConfig(hidden_dims=(8,), max_steps=1)


def job_count(client) -> int:
    with client.app.state.sessionmaker() as session:
        return session.query(Job).count()


@pytest.fixture
def add_version(client):
    """Register a tiny policy trained in-process on random data of the given shape."""
    def add(name="p", obs_dim=4, action="discrete", env_id=None, dataset_id=None):
        rng = np.random.default_rng(0)
        obs = rng.normal(size=(60, obs_dim)).astype(np.float32)
        ids = np.repeat(np.arange(6), 10)
        if action == "discrete":
            spec = ActionSpec("discrete", 1, 2)
            actions = (obs[:, 0] > 0).astype(np.int64)
        else:
            spec = ActionSpec("continuous", 1, None, [-3.0], [3.0])
            actions = obs[:, :1].copy()
        demos = Demonstrations(obs, actions, ids, action_spec=spec)
        register_version(client.app, name=name, demos=demos, config=TrainConfig(hidden_dims=(8,), epochs=1),
                         env_id=env_id, dataset_id=dataset_id)

    return add


class TestEnvs:
    def test_built_in_experts_with_gymnasium_spaces(self, client):
        r = client.get("/v1/envs")
        assert r.status_code == 200, r.text
        envs = {e["id"]: e for e in r.json()}
        for env_id in BUILT_IN_EXPERTS:
            described = envs[env_id]
            assert described["has_expert"] is True
            env = gym.make(env_id)
            try:
                assert described["observation"]["dim"] == int(np.prod(env.observation_space.shape))
                assert described["max_episode_steps"] == env.spec.max_episode_steps
                space = env.action_space
                if isinstance(space, gym.spaces.Discrete):
                    assert described["action"]["type"] == "discrete"
                    assert described["action"]["num_actions"] == int(space.n)
                else:
                    assert described["action"]["type"] == "continuous"
                    assert described["action"]["dim"] == int(np.prod(space.shape))
                    np.testing.assert_allclose(described["action"]["low"], space.low.ravel())
                    np.testing.assert_allclose(described["action"]["high"], space.high.ravel())
            finally:
                env.close()
        assert envs["CartPole-v1"]["action"]["num_actions"] == 2
        assert envs["Pendulum-v1"]["observation"]["dim"] == 3
        assert envs["Pendulum-v1"]["action"]["low"] == [-2.0]
        assert envs["InvertedPendulum-v5"]["observation"]["dim"] == 4
        assert envs["Reacher-v5"]["observation"]["dim"] == 10
        assert envs["Reacher-v5"]["action"]["dim"] == 2

    def test_envs_without_expert_are_marked(self, client):
        envs = {e["id"]: e for e in client.get("/v1/envs").json()}
        if "HalfCheetah-v5" in envs:
            assert envs["HalfCheetah-v5"]["has_expert"] is False


class TestEvaluations:
    def test_accepted_with_env(self, client, add_version):
        add_version()
        r = client.post(
            "/v1/evaluations",
            json={"policy": "p", "env_id": "CartPole-v1", "episodes": 5, "seed": 3, "max_steps": 100},
        )
        assert r.status_code == 202, r.text
        job = r.json()
        assert job["kind"] == "evaluate" and job["status"] == "queued"
        params = dict(job["params"])
        assert isinstance(params.pop("policy_version_id"), int)
        assert params == {
            "policy": "p",
            "version": 1,
            "env_id": "CartPole-v1",
            "episodes": 5,
            "seed": 3,
            "max_steps": 100,
            "execute_steps": None,
            "temporal_ensemble": None,
        }
        assert client.get(f"/v1/jobs/{job['id']}").json()["kind"] == "evaluate"

    def test_chunk_execution_must_fit_the_policy(self, client, add_version):
        add_version()  # an mlp: one action per step
        r = client.post("/v1/evaluations", json={"policy": "p", "env_id": "CartPole-v1", "execute_steps": 2})
        body = assert_problem(r, 422, "execute_steps", "one action per step")
        assert body["errors"][0]["loc"] == ["body", "execute_steps"]

    def test_defaults_and_version_by_number_and_alias(self, client, add_version):
        add_version()
        add_version()
        client.put("/v1/policies/p/aliases/production", json={"version": 1})
        latest = client.post("/v1/evaluations", json={"policy": "p", "env_id": "CartPole-v1"})
        assert latest.status_code == 202, latest.text
        assert latest.json()["params"]["episodes"] == 20 and latest.json()["params"]["seed"] == 0
        assert latest.json()["params"]["version"] == 1  # production
        for version, expected in ((2, 2), ("production", 1)):
            r = client.post(
                "/v1/evaluations", json={"policy": "p", "version": version, "env_id": "CartPole-v1"}
            )
            assert r.status_code == 202 and r.json()["params"]["version"] == expected

    def test_env_from_version_or_dataset(self, client, add_version):
        add_version("own", env_id="CartPole-v1")
        r = client.post("/v1/evaluations", json={"policy": "own", "episodes": 2})
        assert r.status_code == 202 and r.json()["params"]["env_id"] == "CartPole-v1"
        with client.app.state.sessionmaker.begin() as session:
            dataset = Dataset(
                name="d",
                env_id="InvertedPendulum-v5",
                format="npz",
                num_episodes=1,
                num_transitions=1,
                observation_dim=4,
                action={"type": "continuous", "dim": 1},
                episode_return=None,
                sha256="0" * 64,
                size_bytes=1,
                arrays_sha256="0" * 64,
            )
            session.add(dataset)
            session.flush()
            dataset_id = dataset.id
        add_version("via", action="continuous", dataset_id=dataset_id)
        r = client.post("/v1/evaluations", json={"policy": "via", "episodes": 2})
        assert r.status_code == 202, r.text
        assert r.json()["params"]["env_id"] == "InvertedPendulum-v5"

    @pytest.mark.parametrize(
        ("body", "fragment"),
        [
            ({"policy": "nope"}, "nope"),
            ({"policy": "p", "version": 9}, "version 9"),
            ({"policy": "p", "version": "staging"}, "staging"),
        ],
    )
    def test_unknown_policy_or_version(self, client, add_version, body, fragment):
        add_version()
        assert_problem(client.post("/v1/evaluations", json={**body, "env_id": "CartPole-v1"}), 404, fragment)
        assert job_count(client) == 0

    def test_unknown_env(self, client, add_version):
        add_version()
        body = assert_problem(
            client.post("/v1/evaluations", json={"policy": "p", "env_id": "Nope-v0"}), 422, "Nope-v0"
        )
        assert body["errors"][0]["loc"] == ["body", "env_id"]
        assert job_count(client) == 0

    @pytest.mark.parametrize(
        ("env_id", "fragment"),
        [("Pendulum-v1", "observation"), ("InvertedPendulum-v5", "action")],
    )
    def test_env_spaces_must_match_policy(self, client, add_version, env_id, fragment):
        add_version()  # obs 4, 2 discrete actions
        body = assert_problem(
            client.post("/v1/evaluations", json={"policy": "p", "env_id": env_id}), 422, env_id, fragment
        )
        assert body["errors"][0]["loc"] == ["body", "env_id"]
        assert job_count(client) == 0

    def test_camera_policy_needs_its_camera_in_the_env(self, client):
        """Cameras are checked up front (before: 202, then the job failed in the worker)."""
        rng = np.random.default_rng(0)
        side = rng.integers(0, 256, size=(40, 64, 64, 3), dtype=np.uint8)
        demos = Demonstrations(rng.normal(size=(40, 4)).astype(np.float32), rng.uniform(-1, 1, (40, 1)),
                               np.repeat(np.arange(4), 10), images={"side": side},
                               action_spec=ActionSpec("continuous", 1, None, [-3.0], [3.0]))
        register_version(client.app, name="cam", demos=demos, config=TINY)
        r = client.post("/v1/evaluations", json={"policy": "cam", "env_id": "InvertedPendulum-v5"})
        body = assert_problem(r, 422, "InvertedPendulum-v5", "images_side", "no cameras")
        assert body["errors"][0]["loc"] == ["body", "env_id"]
        assert job_count(client) == 0

    def test_state_policy_may_act_in_a_pixel_env(self, client):
        rng = np.random.default_rng(0)
        demos = Demonstrations(rng.normal(size=(40, 6)).astype(np.float32), rng.uniform(-1, 1, (40, 2)),
                               np.repeat(np.arange(4), 10),
                               action_spec=ActionSpec("continuous", 2, None, [-1.0, -1.0], [1.0, 1.0]))
        register_version(client.app, name="arm", demos=demos, config=TINY)
        r = client.post("/v1/evaluations", json={"policy": "arm", "env_id": "bcserve/ReacherPixels-v0"})
        assert r.status_code == 202, r.text

    @pytest.mark.parametrize("episodes", [0, -3, 1.5, "many"])
    def test_bad_episodes(self, client, add_version, episodes):
        add_version()
        body = assert_problem(
            client.post(
                "/v1/evaluations", json={"policy": "p", "env_id": "CartPole-v1", "episodes": episodes}
            ),
            422,
            "episodes",
        )
        assert any("episodes" in e["loc"] for e in body["errors"])
        assert job_count(client) == 0

    @pytest.mark.parametrize("version", [0, -1, 2**31, 10**30, "99999999999999999999"])
    def test_out_of_range_version_is_not_found(self, client, add_version, version):
        add_version()
        assert_problem(
            client.post("/v1/evaluations", json={"policy": "p", "version": version, "env_id": "CartPole-v1"}),
            404,
            "no version",
        )

    @pytest.mark.parametrize(
        ("field", "value"), [("seed", -1), ("seed", 2**31), ("seed", 10**30), ("max_steps", 0)]
    )
    def test_bad_seed_and_max_steps(self, client, add_version, field, value):
        add_version()
        assert_problem(
            client.post("/v1/evaluations", json={"policy": "p", "env_id": "CartPole-v1", field: value}),
            422,
            field,
        )

    def test_episode_limit(self, app_factory):
        from fastapi.testclient import TestClient

        with TestClient(app_factory(max_eval_episodes=10)) as c:
            ok = c.post("/v1/evaluations", json={"policy": "p", "episodes": 10})
            assert ok.status_code == 404  # passes the limit, then finds no policy
            body = assert_problem(
                c.post("/v1/evaluations", json={"policy": "p", "episodes": 11}),
                422,
                "episodes",
                "10",
                "BCSERVE_MAX_EVAL_EPISODES",
            )
            assert body["errors"][0]["loc"] == ["body", "episodes"]

    def test_policy_without_any_env(self, client, add_version):
        add_version()
        body = assert_problem(client.post("/v1/evaluations", json={"policy": "p"}), 422, "env_id")
        assert body["errors"][0]["loc"] == ["body", "env_id"]
        assert job_count(client) == 0

    def test_malformed_json(self, client):
        r = client.post("/v1/evaluations", content=b"{policy", headers={"Content-Type": "application/json"})
        assert_problem(r, 422, "json")


class TestCollect:
    def test_accepted(self, client):
        r = client.post(
            "/v1/datasets/collect", json={"name": "cp", "env_id": "CartPole-v1", "episodes": 3, "seed": 1}
        )
        assert r.status_code == 202, r.text
        job = r.json()
        assert job["kind"] == "collect" and job["status"] == "queued"
        assert job["params"] == {
            "name": "cp",
            "env_id": "CartPole-v1",
            "episodes": 3,
            "seed": 1,
            "max_steps": None,
        }
        listed = client.get("/v1/jobs", params={"kind": "collect"}).json()
        assert [j["id"] for j in listed["data"]] == [job["id"]]

    @pytest.mark.parametrize("env_id", BUILT_IN_EXPERTS)
    def test_every_built_in_expert(self, client, env_id):
        r = client.post("/v1/datasets/collect", json={"name": "x", "env_id": env_id, "episodes": 1})
        assert r.status_code == 202, r.text

    @pytest.mark.parametrize(
        ("body", "status", "fragments"),
        [
            ({"env_id": "Nope-v0"}, 422, ("Nope-v0", "CartPole-v1")),
            ({"env_id": "HalfCheetah-v5"}, 422, ("HalfCheetah-v5", "expert")),
            ({"env_id": "CartPole-v1", "episodes": 0}, 422, ("episodes",)),
            ({"env_id": "CartPole-v1", "episodes": -1}, 422, ("episodes",)),
            ({"env_id": "CartPole-v1", "episodes": 1001}, 422, ("episodes", "1000")),
            ({"env_id": "CartPole-v1", "name": ""}, 422, ("name",)),
            ({"name": "x", "env_id": None}, 422, ("env_id",)),
        ],
    )
    def test_rejected(self, client, body, status, fragments):
        assert_problem(client.post("/v1/datasets/collect", json={"name": "x", **body}), status, *fragments)
        assert job_count(client) == 0

    def test_missing_env_id(self, client):
        assert_problem(client.post("/v1/datasets/collect", json={"name": "x"}), 422, "env_id")
