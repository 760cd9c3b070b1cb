"""Policies, aliases, artifacts and /v1/predict over HTTP, on policies trained in-process."""

from __future__ import annotations

import io

import numpy as np
import onnxruntime as ort
import pytest

from app.db.models import PolicyVersion
from app.db.registry import add_policy_version
from learning.algos.bc import train_bc
from learning.data.demonstrations import ActionSpec, Demonstrations
from learning.serving.policy import Policy as LoadedPolicy
from learning.train.config import TrainConfig
from tests.helpers import assert_problem, register_version


def demos(kind: str, n=400, obs_dim=4, seed=0) -> Demonstrations:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, obs_dim)).astype(np.float32)
    ids = np.repeat(np.arange(10), n // 10)
    if kind == "discrete":
        return Demonstrations(obs, (obs[:, 0] > 0).astype(np.int64), ids,
                              action_spec=ActionSpec("discrete", 1, 2))
    actions = (obs[:, :2] * [1.0, -2.0]).astype(np.float32)
    return Demonstrations(obs, actions, ids,
                          action_spec=ActionSpec("continuous", 2, None, [-5, -5], [5, 5]))


@pytest.fixture
def add_version_to():
    """Train a tiny policy in-process and register it as the next version of ``name`` in ``app``."""

    def add(app, name: str, kind: str = "continuous", ensemble_size: int = 1, goal_dims=(),
            seed: int = 0) -> LoadedPolicy:
        config = TrainConfig(hidden_dims=(16, 16), epochs=3, ensemble_size=ensemble_size, seed=seed)
        return register_version(app, name=name, demos=demos(kind, seed=seed), config=config,
                                goal_dims=goal_dims)[0]

    return add


@pytest.fixture
def add_version(client, add_version_to):
    return lambda name, **kwargs: add_version_to(client.app, name, **kwargs)


OBS = [0.5, -0.2, 0.1, 0.0]


class TestVersionsAndAliases:
    def test_list_and_get(self, client, add_version):
        add_version("p")
        add_version("p", seed=1)
        assert client.get("/v1/policies").json() == [
            {"name": "p", "latest_version": 2, "aliases": {}}
        ]
        versions = client.get("/v1/policies/p/versions").json()
        assert [v["version"] for v in versions] == [1, 2]
        one = client.get("/v1/policies/p/versions/1").json()
        assert one["policy"] == "p" and one["evaluations"] == [] and one["observation_dim"] == 4

    def test_default_is_production_else_latest(self, client, add_version):
        add_version("p")
        add_version("p", seed=1)
        ask = {"policy": "p", "observation": OBS}
        assert client.post("/v1/predict", json=ask).json()["version"] == 2
        r = client.put("/v1/policies/p/aliases/production", json={"version": 1})
        assert r.json() == {"policy": "p", "alias": "production", "version": 1}
        assert client.post("/v1/predict", json=ask).json()["version"] == 1
        assert client.post("/v1/predict", json={**ask, "version": "production"}).json()["version"] == 1
        assert client.post("/v1/predict", json={**ask, "version": 2}).json()["version"] == 2
        assert client.get("/v1/policies").json()[0]["aliases"] == {"production": 1}
        assert client.delete("/v1/policies/p/aliases/production").status_code == 204
        assert client.post("/v1/predict", json=ask).json()["version"] == 2

    def test_alias_errors(self, client, add_version):
        add_version("p")
        assert_problem(client.put("/v1/policies/p/aliases/staging", json={"version": 9}), 404, "version 9")
        assert_problem(client.put("/v1/policies/p/aliases/bad alias!", json={"version": 1}), 422)
        assert_problem(client.delete("/v1/policies/p/aliases/none"), 404, "alias")
        assert_problem(client.get("/v1/policies/nope/versions"), 404, "nope")

    def test_non_ascii_digits_are_an_alias_name_not_a_number(self, client, add_version):
        add_version("p")  # "³".isdigit() is true, int("³") fails: found by fuzzing
        assert_problem(client.get("/v1/policies/p/versions/³"), 404, "³")
        assert client.get("/v2/models/p/versions/³").status_code == 404
        ask = {"policy": "p", "version": "²", "observation": OBS}
        assert client.post("/v1/predict", json=ask).status_code == 404


class TestPredict:
    def test_single_and_batch_match_in_process(self, client, add_version):
        policy = add_version("p")
        batch = np.random.default_rng(5).normal(size=(64, 4)).astype(np.float32)
        single = client.post("/v1/predict", json={"policy": "p", "observation": OBS}).json()
        assert "uncertainty" not in single
        np.testing.assert_allclose(single["action"], policy.predict(np.array([OBS], np.float32)).actions[0],
                                   rtol=1e-5, atol=1e-6)
        many = client.post("/v1/predict", json={"policy": "p", "observations": batch.tolist()}).json()
        np.testing.assert_allclose(many["actions"], policy.predict(batch).actions, rtol=1e-5, atol=1e-6)

    def test_continuous_ensemble_std(self, client, add_version):
        policy = add_version("e", ensemble_size=5)
        body = client.post("/v1/predict", json={"policy": "e", "observation": OBS}).json()
        expected = policy.predict(np.array([OBS], np.float32))
        np.testing.assert_allclose(body["uncertainty"]["std"], expected.std[0], rtol=1e-5, atol=1e-6)
        assert all(s > 0 for s in body["uncertainty"]["std"])

    def test_discrete_ensemble_probabilities(self, client, add_version):
        add_version("d", kind="discrete", ensemble_size=3)
        body = client.post("/v1/predict", json={"policy": "d", "observations": [OBS, OBS]}).json()
        u = body["uncertainty"]
        assert len(body["actions"]) == 2 and body["actions"][0] in (0, 1)
        assert np.allclose(np.sum(u["probabilities"], axis=1), 1.0, atol=1e-5)
        assert len(u["entropy"]) == 2 and all(0 <= a <= 1 for a in u["agreement"])

    def test_single_member_uncertainty_on_request(self, client, add_version):
        add_version("p")
        body = client.post("/v1/predict", json={"policy": "p", "observation": OBS,
                                                "return_uncertainty": True}).json()
        assert body["uncertainty"]["std"] == [0.0, 0.0]

    def test_goal_conditioned(self, client, add_version):
        add_version("g", goal_dims=(2, 3))
        ok = client.post("/v1/predict", json={"policy": "g", "observation": OBS, "goal": [0.1, 0.2]})
        assert ok.status_code == 200, ok.text
        assert_problem(client.post("/v1/predict", json={"policy": "g", "observation": OBS}), 422, "goal")

    @pytest.mark.parametrize(
        ("body", "status", "fragment"),
        [
            ({"policy": "nope", "observation": OBS}, 404, "nope"),
            ({"policy": "p", "version": 7, "observation": OBS}, 404, "version 7"),
            ({"policy": "p", "version": "staging", "observation": OBS}, 404, "staging"),
            ({"policy": "p", "observation": [1.0, 2.0]}, 422, "4"),
            ({"policy": "p", "observations": [OBS, [1.0]]}, 422, "same length"),
            ({"policy": "p"}, 422, "observation"),
            ({"policy": "p", "observation": OBS, "observations": [OBS]}, 422, "not both"),
        ],
    )
    def test_bad_requests(self, client, add_version, body, status, fragment):
        add_version("p")
        assert_problem(client.post("/v1/predict", json=body), status, fragment)

    def test_nan_and_inf(self, client, add_version):
        add_version("p")
        for bad in ("NaN", "Infinity"):
            content = f'{{"policy": "p", "observation": [{bad}, 0, 0, 0]}}'
            r = client.post("/v1/predict", content=content, headers={"Content-Type": "application/json"})
            assert_problem(r, 422)

    def test_batch_limit(self, app_factory):
        from fastapi.testclient import TestClient

        with TestClient(app_factory(max_predict_batch=4)) as c:
            r = c.post("/v1/predict", json={"policy": "p", "observations": [OBS] * 5})
            assert_problem(r, 422, "batch limit")

    def test_corrupted_artifact_is_a_clear_error(self, client, add_version):
        add_version("p")
        with client.app.state.sessionmaker() as session:
            sha = session.query(PolicyVersion).one().weights_sha256
        client.app.state.store.local_path(sha).write_bytes(b"not safetensors")
        # issue 23: the bytes no longer hash to their name: 500 artifact-corrupted, quarantined
        body = assert_problem(client.post("/v1/predict", json={"policy": "p", "observation": OBS}), 500,
                              "corrupted", sha, "policy p v1 (weights)")
        assert body["type"].endswith("/artifact-corrupted")


class TestArtifacts:
    def test_safetensors_and_config(self, client, add_version):
        policy = add_version("p")
        weights = client.get("/v1/policies/p/versions/1/artifact?format=safetensors").content
        config = client.get("/v1/policies/p/versions/1/artifact?format=config").text
        again = LoadedPolicy.from_files(weights, config)
        x = np.random.default_rng(1).normal(size=(8, 4)).astype(np.float32)
        np.testing.assert_allclose(again.predict(x).actions, policy.predict(x).actions)

    @pytest.mark.parametrize(
        ("kind", "ensemble_size"), [("continuous", 1), ("continuous", 3), ("discrete", 3)]
    )
    def test_onnx_matches_served_policy(self, client, add_version, kind, ensemble_size):
        add_version("o", kind=kind, ensemble_size=ensemble_size)
        onnx_bytes = client.get("/v1/policies/o/versions/1/artifact?format=onnx").content
        session = ort.InferenceSession(onnx_bytes, providers=["CPUExecutionProvider"])
        x = np.random.default_rng(2).normal(size=(16, 4)).astype(np.float32)
        served = client.post("/v1/predict", json={"policy": "o", "observations": x.tolist()}).json()
        input_name = session.get_inputs()[0].name
        outputs = dict(zip([o.name for o in session.get_outputs()],
                           session.run(None, {input_name: x}), strict=True))
        actions = next(v for k, v in outputs.items() if "action" in k)
        np.testing.assert_allclose(actions, served["actions"], rtol=1e-4, atol=1e-5)

    def test_unknown_format(self, client, add_version):
        add_version("p")
        assert_problem(client.get("/v1/policies/p/versions/1/artifact?format=pt"), 422, "format")


def test_policy_artifacts_are_not_pickles(client, add_version):
    add_version("p")
    weights = client.get("/v1/policies/p/versions/1/artifact").content
    assert not weights.startswith(b"\x80")  # a pickle's PROTO opcode
    import safetensors.numpy

    assert safetensors.numpy.load(io.BytesIO(weights).getvalue())


def test_policy_cache_is_bounded_lru(app_factory):
    from fastapi.testclient import TestClient

    app = app_factory(policy_cache_size=2)
    store = app.state.store
    with TestClient(app) as client:
        for seed in range(3):
            policy = train_bc(TrainConfig(hidden_dims=(8,), epochs=1, seed=seed), demos("continuous")).policy
            weights, config_json = policy.to_files()
            with app.state.sessionmaker.begin() as session:
                add_policy_version(
                    session, policy_name="c", algorithm="bc", config={}, observation_dim=4,
                    action=policy.spec.action.to_dict(), goal_dims=[], ensemble_size=1, metrics={},
                    weights_sha256=store.put_bytes(weights),
                    config_sha256=store.put_bytes(config_json.encode()),
                )
        cache = app.state.policy_cache
        for version in (1, 2, 1, 3):
            assert client.post("/v1/predict", json={"policy": "c", "version": version,
                                                    "observation": OBS}).status_code == 200
        assert len(cache) == 2
        assert set(cache._items) == {v.id for v in _versions(app, (1, 3))}


def _versions(app, numbers):
    with app.state.sessionmaker() as session:
        return session.query(PolicyVersion).filter(PolicyVersion.version.in_(numbers)).all()


class TestAliasHistory:
    def test_every_move_is_recorded_in_order(self, client, add_version):
        add_version("p")
        add_version("p", seed=1)
        assert client.get("/v1/policies/p/aliases/history").json() == []
        client.put("/v1/policies/p/aliases/production", json={"version": 1})
        client.put("/v1/policies/p/aliases/production", json={"version": 2})
        client.put("/v1/policies/p/aliases/production", json={"version": 1})  # rollback
        client.delete("/v1/policies/p/aliases/production")
        history = client.get("/v1/policies/p/aliases/history").json()
        assert [(h["alias"], h["previous_version"], h["version"]) for h in history] == [
            ("production", None, 1), ("production", 1, 2), ("production", 2, 1), ("production", 1, None),
        ]
        assert all(h["key_name"] is None for h in history)
        times = [h["changed_at"] for h in history]
        assert times == sorted(times)

    def test_refused_moves_leave_no_entry(self, client, add_version):
        add_version("p")
        assert_problem(client.put("/v1/policies/p/aliases/production", json={"version": 5}), 404)
        assert_problem(client.delete("/v1/policies/p/aliases/production"), 404)
        assert client.get("/v1/policies/p/aliases/history").json() == []
        assert_problem(client.get("/v1/policies/nope/aliases/history"), 404, "nope")

    def test_key_name_is_recorded(self, app_factory, add_version_to):
        from fastapi.testclient import TestClient

        from app.auth import hash_key
        from app.db.models import ApiKeyRow

        app = app_factory(api_keys="envkey:admin,reader:read")
        with TestClient(app) as c:
            with app.state.sessionmaker.begin() as session:
                session.add(ApiKeyRow(key_sha256=hash_key("dbkey"), role="admin", name="deploy-bot"))
            add_version_to(app, "p")
            for key in ("envkey", "dbkey"):
                r = c.put("/v1/policies/p/aliases/production", json={"version": 1},
                          headers={"Authorization": f"Bearer {key}"})
                assert r.status_code == 200, r.text
            read = {"Authorization": "Bearer reader"}
            assert_problem(c.put("/v1/policies/p/aliases/production", json={"version": 1}, headers=read), 403)
            history = c.get("/v1/policies/p/aliases/history", headers=read).json()
        assert [h["key_name"] for h in history] == ["BCSERVE_API_KEYS[0]", "deploy-bot"]
        assert "envkey" not in str(history)


class TestVersionNotes:
    def test_patch_description_and_tags(self, client, add_version):
        add_version("p")
        fresh = client.get("/v1/policies/p/versions/1").json()
        assert fresh["description"] is None and fresh["tags"] == {}
        notes = {"description": "first try", "tags": {"team": "arm"}}
        r = client.patch("/v1/policies/p/versions/1", json=notes)
        assert r.status_code == 200, r.text
        assert r.json()["description"] == "first try" and r.json()["tags"] == {"team": "arm"}
        r = client.patch("/v1/policies/p/versions/1", json={"tags": {"stage": "candidate"}})
        assert r.json()["description"] == "first try" and r.json()["tags"] == {"stage": "candidate"}
        assert client.get("/v1/policies/p/versions").json()[0]["tags"] == {"stage": "candidate"}
        client.put("/v1/policies/p/aliases/production", json={"version": 1})
        r = client.patch("/v1/policies/p/versions/production", json={"description": None})
        assert r.json()["description"] is None and r.json()["tags"] == {"stage": "candidate"}

    @pytest.mark.parametrize(
        ("body", "fragment"),
        [
            ({}, "description"),
            ({"description": "x" * 5001}, "description"),
            ({"tags": {"bad key!": "v"}}, "tags"),
            ({"tags": {"k": "v" * 501}}, "tags"),
            ({"tags": {f"k{i}": "v" for i in range(51)}}, "tags"),
            ({"tags": {"k": 3}}, "tags"),
            ({"tags": ["a", "b"]}, "tags"),
            ({"weights": "x"}, "weights"),
        ],
    )
    def test_bad_values_are_422(self, client, add_version, body, fragment):
        add_version("p")
        assert_problem(client.patch("/v1/policies/p/versions/1", json=body), 422, fragment)
        assert client.get("/v1/policies/p/versions/1").json()["tags"] == {}

    def test_unknown_version_is_404(self, client, add_version):
        add_version("p")
        assert_problem(client.patch("/v1/policies/p/versions/9", json={"description": "x"}), 404, "version 9")


class TestPredictMetrics:
    def test_predictions_by_policy_and_version(self, client, add_version):
        from tests.app.test_metrics import scrape

        add_version("p")
        add_version("p", seed=1)
        for _ in range(2):
            client.post("/v1/predict", json={"policy": "p", "version": 1, "observation": OBS})
        client.post("/v1/predict", json={"policy": "p", "observations": [OBS] * 5})
        client.post("/v1/predict", json={"policy": "ghost", "observation": OBS})  # 404: not counted
        m = scrape(client)
        v1, v2 = (("policy", "p"), ("version", "1")), (("policy", "p"), ("version", "2"))
        assert m[("bcserve_predictions_total", v1)] == 2 and m[("bcserve_predictions_total", v2)] == 1
        assert m[("bcserve_predicted_observations_total", v2)] == 5
        assert m[("bcserve_predict_duration_seconds_count", (("policy", "p"),))] == 3
        assert 0 < m[("bcserve_predict_duration_seconds_sum", (("policy", "p"),))] < 10
        assert not any(dict(k[1]).get("policy") == "ghost" for k in m)
        assert m[("bcserve_policy_cache_policies", ())] == 2


class TestFamilies:
    """gmm, act and diffusion over HTTP: chunks, history, seed, uncertainty, artifacts."""

    @pytest.fixture
    def add_family(self, client):
        def add(name: str, policy_type: str, **options) -> LoadedPolicy:
            store = client.app.state.store
            config = TrainConfig.from_dict(
                {"policy_type": policy_type, "hidden_dims": [16], "max_steps": 3, **options}
            )
            policy = train_bc(config, demos("continuous")).policy
            weights, config_json = policy.to_files()
            with client.app.state.sessionmaker.begin() as session:
                add_policy_version(
                    session,
                    policy_name=name,
                    algorithm="bc",
                    config=config.to_dict(),
                    observation_dim=4,
                    action=policy.spec.action.to_dict(),
                    goal_dims=[],
                    ensemble_size=1,
                    metrics={},
                    weights_sha256=store.put_bytes(weights),
                    config_sha256=store.put_bytes(config_json.encode()),
                )
            return policy

        return add

    def test_act_answers_chunks_and_takes_a_history(self, client, add_family):
        policy = add_family("a", "act", chunk_size=3, history=2, d_model=16)
        assert client.get("/v1/policies/a/versions/1").json()["policy_type"] == "act"
        past = [[0.1, 0.2, 0.3, 0.4], [0.0, 0.1, 0.2, 0.3]]
        r = client.post("/v1/predict", json={"policy": "a", "observation": OBS, "history": past})
        assert r.status_code == 200, r.text
        body = r.json()
        want = policy.predict(np.array([OBS], np.float32), history=np.array([past], np.float32))
        np.testing.assert_allclose(body["action_chunks"], want.action_chunks, rtol=1e-5)
        np.testing.assert_allclose(body["action"], want.actions[0], rtol=1e-5)
        assert np.asarray(body["action_chunks"]).shape == (1, 3, 2)
        batch = client.post(
            "/v1/predict", json={"policy": "a", "observations": [OBS] * 2, "history": [past] * 2}
        )
        assert np.asarray(batch.json()["action_chunks"]).shape == (2, 3, 2)
        assert_problem(
            client.post("/v1/predict", json={"policy": "a", "observation": OBS, "history": past[:1]}),
            422,
            "history",
            "(1, 2, 4)",
        )

    def test_diffusion_is_seeded_and_spreads_its_samples(self, client, add_family):
        add_family("d", "diffusion", horizon=4, history=0, sampling_steps=3)
        ask = {"policy": "d", "observations": [OBS, OBS], "seed": 5}
        first, again = (client.post("/v1/predict", json=ask).json() for _ in range(2))
        assert first["action_chunks"] == again["action_chunks"]
        assert np.all(np.asarray(first["uncertainty"]["std"]) > 0)
        other = client.post("/v1/predict", json={**ask, "seed": 6}).json()
        assert other["action_chunks"] != first["action_chunks"]
        assert_problem(client.get("/v1/policies/d/versions/1/artifact?format=onnx"), 422, "safetensors only")

    def test_gmm_reports_mode_weights_and_samples_with_a_seed(self, client, add_family):
        add_family("g", "gmm", num_modes=3)
        body = client.post("/v1/predict", json={"policy": "g", "observation": OBS}).json()
        assert len(body["uncertainty"]["mode_weights"]) == 3 and len(body["uncertainty"]["std"]) == 2
        assert "action_chunks" not in body
        sampled = [
            client.post("/v1/predict", json={"policy": "g", "observation": OBS, "seed": s}).json()
            for s in (1, 1, 2)
        ]
        assert sampled[0]["action"] == sampled[1]["action"] != sampled[2]["action"]
        onnx = client.get("/v1/policies/g/versions/1/artifact?format=onnx")
        assert onnx.status_code == 200
        sess = ort.InferenceSession(onnx.content, providers=["CPUExecutionProvider"])
        (actions, *_rest) = sess.run(None, {"observations": np.array([OBS], np.float32)})
        np.testing.assert_allclose(actions[0], body["action"], rtol=1e-5)

    def test_history_for_a_policy_without_one_is_refused(self, client, add_family):
        add_family("g", "gmm")
        r = client.post("/v1/predict", json={"policy": "g", "observation": OBS, "history": [OBS]})
        assert_problem(r, 422, "history")

    def test_goal_for_a_policy_without_goals_is_refused(self, client, add_family):
        add_family("n", "act", chunk_size=2, d_model=16)
        r = client.post("/v1/predict", json={"policy": "n", "observation": OBS, "goal": [0.1]})
        assert_problem(r, 422, "goal")
