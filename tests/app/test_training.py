"""POST /v1/training-jobs (validation up front, presets, job kinds) and the jobs resource."""

from __future__ import annotations

import base64
import io
from dataclasses import fields
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest
from PIL import Image

from app.db.models import Job
from learning.algos.registry import ALGORITHMS
from learning.models.registry import FAMILIES
from tests.helpers import assert_problem


def episodes(obs_dim=4, kind="discrete", n=4, length=15, seed=0, num_actions=2, act_dim=1):
    """JSON episodes: discrete actions in [0, num_actions), continuous (length, act_dim), or none."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        ep = {"observations": rng.normal(size=(length, obs_dim)).round(4).tolist()}
        if kind == "discrete":
            ep["actions"] = (np.arange(length) % num_actions).tolist()
        elif kind == "continuous":
            ep["actions"] = rng.uniform(-0.5, 0.5, size=(length, act_dim)).round(4).tolist()
        out.append(ep)
    return out


def make_dataset(client, name="d", env_id=None, goal_dims=None, **kw) -> dict:
    body = {"name": name, "episodes": episodes(**kw)}
    if env_id:
        body["env_id"] = env_id
    if goal_dims is not None:
        body["goal_dims"] = goal_dims
    r = client.post("/v1/datasets", json=body)
    assert r.status_code == 201, r.text
    return r.json()


def job_count(client) -> int:
    with client.app.state.sessionmaker() as session:
        return session.query(Job).count()


def camera_dataset(client, state_dim: int) -> dict:
    """Two 3-row JSON episodes with an 8x8 ``top`` camera, ``state_dim`` state and 1-dim actions."""
    buf = io.BytesIO()
    Image.new("RGB", (8, 8), (90, 90, 90)).save(buf, format="PNG")
    episode = {"images": {"top": [base64.b64encode(buf.getvalue()).decode("ascii")] * 3},
               "actions": [[0.1], [0.2], [0.3]]}
    if state_dim:
        episode["observations"] = [[0.0] * state_dim] * 3
    r = client.post("/v1/datasets", json={"name": "cams", "episodes": [episode, episode]})
    assert r.status_code == 201, r.text
    return r.json()


@pytest.fixture
def cartpole(client) -> dict:
    """A discrete CartPole-shaped dataset (obs 4, 2 actions) whose env_id is CartPole-v1."""
    return make_dataset(client, "cartpole", env_id="CartPole-v1")


def post(client, dataset_id, **body):
    return client.post("/v1/training-jobs", json={"dataset_id": dataset_id, "policy_name": "p", **body})


class TestAccepted:
    def test_queued_train_job_with_defaults(self, client, cartpole):
        r = post(client, cartpole["id"])
        assert r.status_code == 202, r.text
        job = r.json()
        assert job["kind"] == "train" and job["status"] == "queued" and job["progress"] == 0
        assert job["started_at"] is None and job["finished_at"] is None and job["result"] is None
        params = job["params"]
        assert params["dataset_id"] == cartpole["id"] and params["policy_name"] == "p"
        assert params["algorithm"] == "bc" and params["env_id"] == "CartPole-v1"
        config = params["config"]
        assert config["hidden_dims"] == [256, 256] and config["lr"] == 1e-3
        assert config["batch_size"] == 256 and config["epochs"] == 100
        assert config["activation"] == "relu" and config["val_split"] == 0.1
        assert config["ensemble_size"] == 1 and config["normalize_observations"] is True
        assert client.get(f"/v1/jobs/{job['id']}").json() == job
        assert job_count(client) == 1

    @pytest.mark.parametrize(
        ("preset", "hidden", "lr", "batch"),
        [
            ("conservative", [128, 128], 1e-4, 128),
            ("standard", [256, 256], 1e-3, 256),
            ("aggressive", [512, 512, 256], 3e-3, 512),
        ],
    )
    def test_presets(self, client, cartpole, preset, hidden, lr, batch):
        config = post(client, cartpole["id"], preset=preset).json()["params"]["config"]
        assert (config["hidden_dims"], config["lr"], config["batch_size"]) == (hidden, lr, batch)

    def test_overrides_win_over_preset(self, client, cartpole):
        r = post(
            client,
            cartpole["id"],
            preset="aggressive",
            config={
                "lr": 5e-4,
                "ensemble_size": 3,
                "activation": "tanh",
                "augmentation": {"copies": 2, "noise_std": 0.01},
            },
        )
        assert r.status_code == 202, r.text
        params = r.json()["params"]
        assert params["preset"] == "aggressive"
        config = params["config"]
        assert config["hidden_dims"] == [512, 512, 256] and config["batch_size"] == 512
        assert config["lr"] == 5e-4 and config["ensemble_size"] == 3
        assert config["activation"] == "tanh"
        assert config["augmentation"] == {"copies": 2, "noise_std": 0.01}

    def test_request_env_id_wins_over_dataset_env(self, client):
        dataset = make_dataset(client, kind="continuous")
        r = post(client, dataset["id"], env_id="InvertedPendulum-v5")
        assert r.status_code == 202, r.text
        assert r.json()["params"]["env_id"] == "InvertedPendulum-v5"

    def test_dagger_job(self, client, cartpole):
        r = post(client, cartpole["id"], algorithm="dagger", options={"iterations": 2})
        assert r.status_code == 202, r.text
        job = r.json()
        assert job["kind"] == "dagger" and job["params"]["algorithm"] == "dagger"
        assert job["params"]["env_id"] == "CartPole-v1"  # from the dataset
        assert job["params"]["options"] == {"iterations": 2, "episodes_per_iteration": 10, "beta": 0.5}

    def test_bco_on_observation_only_dataset(self, client):
        dataset = make_dataset(client, kind="none")
        r = post(client, dataset["id"], algorithm="bco", env_id="CartPole-v1")
        assert r.status_code == 202, r.text
        assert r.json()["kind"] == "train" and r.json()["params"]["algorithm"] == "bco"

    def test_observation_mask_outside_goal_dims(self, client):
        dataset = make_dataset(client, goal_dims=[2, 3])
        r = post(client, dataset["id"], config={"observation_mask": [0]})
        assert r.status_code == 202, r.text
        assert r.json()["params"]["config"]["observation_mask"] == [0]

    @pytest.mark.parametrize("state_dim", [0, 2])
    def test_cameras_are_input_enough(self, client, state_dim):
        """A camera dataset without state (or with all of it masked) still has an input: accepted."""
        dataset = camera_dataset(client, state_dim)
        assert dataset["observation_dim"] == state_dim and dataset["images"] == {"top": [8, 8, 3]}
        accepted = post(client, dataset["id"], config={"observation_mask": list(range(state_dim))})
        assert accepted.status_code == 202, accepted.text


class TestRejected:
    @pytest.mark.parametrize(
        ("config", "fragments"),
        [
            ({"learning_rate": 0.1}, ("learning_rate", "unknown")),
            ({"activation": "sigmoid"}, ("activation", "relu", "tanh", "elu")),
            ({"lr": -0.001}, ("lr",)),
            ({"lr": 0}, ("lr",)),
            ({"ensemble_size": 0}, ("ensemble_size",)),
            ({"batch_size": 0}, ("batch_size",)),
            ({"hidden_dims": "256"}, ("hidden_dims",)),
            ({"dropout": 1.5}, ("dropout",)),
            ({"augmentation": {"copies": 1, "sigma": 0.1}}, ("augmentation.sigma",)),
            ({"early_stopping_patience": 3, "val_split": 0}, ("early_stopping_patience",)),
            ({"observation_mask": [0, 0]}, ("observation_mask",)),
        ],
    )
    def test_bad_config(self, client, cartpole, config, fragments):
        body = assert_problem(post(client, cartpole["id"], config=config), 422, *fragments)
        assert body["errors"][0]["loc"] == ["body", "config", fragments[0].split(".")[0]]
        assert job_count(client) == 0

    @pytest.mark.parametrize(
        ("body", "field"),
        [
            ({"preset": "extreme"}, "preset"),
            ({"policy_name": "bad name!"}, "policy_name"),
            ({"policy_name": ""}, "policy_name"),
            ({"algorithm": "ppo"}, "algorithm"),
            ({"config": [1, 2]}, "config"),
        ],
    )
    def test_bad_fields(self, client, cartpole, body, field):
        problem = assert_problem(post(client, cartpole["id"], **body), 422, field)
        assert any(field in e["loc"] for e in problem["errors"])
        assert job_count(client) == 0

    @pytest.mark.parametrize(
        ("algorithm", "options", "fragment"),
        [
            ("dagger", {"iterations": 0}, "options.iterations"),
            ("dagger", {"beta": 2}, "options.beta"),
            ("bc", {"iterations": 3}, "options.iterations"),
        ],
    )
    def test_bad_options(self, client, cartpole, algorithm, options, fragment):
        body = assert_problem(
            post(client, cartpole["id"], algorithm=algorithm, options=options), 422, fragment
        )
        assert body["errors"][0]["loc"][:2] == ["body", "options"]
        assert job_count(client) == 0

    @pytest.mark.parametrize(
        ("algorithm", "field", "value"),
        [(name, f.name, f.metadata[bound] + step)
         for name, a in ALGORITHMS.items() for f in fields(a.options) if "ge" in f.metadata
         for bound, step in (("ge", -1), ("le", 1))],
    )
    def test_options_outside_the_learning_cores_bounds(self, client, cartpole, algorithm, field, value):
        """The POST refuses exactly what the algorithm's options dataclass refuses, naming the field."""
        with pytest.raises(ValueError, match=field):
            ALGORITHMS[algorithm].options(**{field: value})
        body = assert_problem(
            post(client, cartpole["id"], algorithm=algorithm, options={field: value}), 422, f"options.{field}"
        )
        assert body["errors"][0]["loc"] == ["body", "options", field]
        assert job_count(client) == 0

    def test_missing_fields(self, client):
        problem = assert_problem(client.post("/v1/training-jobs", json={}), 422, "policy_name")
        assert len(problem["errors"]) == 1  # dataset_id is optional in the schema (rl takes none)
        missing = client.post("/v1/training-jobs", json={"policy_name": "p"})
        assert assert_problem(missing, 422, "needs dataset_id")["errors"][0]["loc"] == ["body", "dataset_id"]

    def test_unknown_dataset(self, client):
        assert_problem(post(client, "nosuchdataset"), 404, "nosuchdataset")
        assert job_count(client) == 0

    def test_malformed_json(self, client):
        r = client.post(
            "/v1/training-jobs", content=b'{"dataset_id": "x", ', headers={"Content-Type": "application/json"}
        )
        assert_problem(r, 422, "json")
        assert job_count(client) == 0

    def test_bc_needs_actions(self, client):
        dataset = make_dataset(client, kind="none", env_id="CartPole-v1")
        assert_problem(post(client, dataset["id"]), 422, "no actions", "bco", "algorithm")
        assert job_count(client) == 0

    @pytest.mark.parametrize("algorithm", ["bco", "dagger"])
    def test_needs_env_id(self, client, algorithm):
        dataset = make_dataset(client, kind="none" if algorithm == "bco" else "discrete")
        body = assert_problem(post(client, dataset["id"], algorithm=algorithm), 422, "env_id")
        assert body["errors"][0]["loc"] == ["body", "env_id"]
        assert job_count(client) == 0

    def test_dagger_needs_built_in_expert(self, client):
        dataset = make_dataset(client, obs_dim=17, kind="continuous", act_dim=6)
        body = assert_problem(
            post(client, dataset["id"], algorithm="dagger", env_id="HalfCheetah-v5"),
            422,
            "HalfCheetah-v5",
            "expert",
        )
        assert body["errors"][0]["loc"] == ["body", "env_id"]
        assert job_count(client) == 0

    def test_unknown_env(self, client, cartpole):
        body = assert_problem(
            post(client, cartpole["id"], env_id="NoSuchEnv-v0"), 422, "NoSuchEnv-v0", "CartPole-v1"
        )
        assert body["errors"][0]["loc"] == ["body", "env_id"]

    @pytest.mark.parametrize(
        ("env_id", "fragment"),
        [
            ("Pendulum-v1", "observation"),  # obs 3 vs 4
            ("InvertedPendulum-v5", "continuous"),  # obs 4 but continuous actions
            ("Acrobot-v1", "observation"),
        ],
    )
    def test_env_spaces_must_match_dataset(self, client, cartpole, env_id, fragment):
        body = assert_problem(post(client, cartpole["id"], env_id=env_id), 422, env_id, fragment)
        assert body["errors"][0]["loc"] == ["body", "env_id"]
        assert job_count(client) == 0

    def test_more_discrete_actions_than_env(self, client):
        dataset = make_dataset(client, num_actions=3)
        assert_problem(post(client, dataset["id"], env_id="CartPole-v1"), 422, "action")

    @pytest.mark.parametrize("algorithm", ["bco", "dagger"])
    def test_goal_conditioned_datasets_train_with_bc_only(self, client, algorithm):
        dataset = make_dataset(
            client, env_id="CartPole-v1", goal_dims=[3], kind="none" if algorithm == "bco" else "discrete"
        )
        body = assert_problem(post(client, dataset["id"], algorithm=algorithm), 422, "bc")
        assert body["errors"][0]["loc"] == ["body", "algorithm"]
        assert job_count(client) == 0

    def test_observation_mask_dropping_goal_dims(self, client):
        dataset = make_dataset(client, goal_dims=[2, 3])
        body = assert_problem(
            post(client, dataset["id"], config={"observation_mask": [1, 3]}),
            422,
            "observation_mask",
            "goal_dims",
        )
        assert body["errors"][0]["loc"] == ["body", "config", "observation_mask"]
        assert job_count(client) == 0

    @pytest.mark.parametrize("algorithm", ["bc", "dagger"])
    def test_camera_data_needs_its_camera_in_the_env(self, client, algorithm):
        """Cameras are checked up front (before: 202, then a DAgger job failed in the worker)."""
        dataset = camera_dataset(client, 4)
        body = assert_problem(post(client, dataset["id"], algorithm=algorithm, env_id="InvertedPendulum-v5"),
                              422, "InvertedPendulum-v5", "images_top", "no cameras")
        assert body["errors"][0]["loc"] == ["body", "env_id"]
        assert job_count(client) == 0

    @pytest.mark.parametrize(("mask", "fragment"), [([4], "4"), ([0, 1, 2, 3], "every")])
    def test_observation_mask_must_fit_the_dataset(self, client, cartpole, mask, fragment):
        body = assert_problem(
            post(client, cartpole["id"], config={"observation_mask": mask}), 422, "observation_mask", fragment
        )
        assert body["errors"][0]["loc"] == ["body", "config", "observation_mask"]
        assert job_count(client) == 0


T0 = datetime(2024, 1, 1, tzinfo=UTC)


def insert_jobs(client, *rows: dict) -> list[str]:
    """Insert Job rows directly (in order, one second apart); returns their ids."""
    with client.app.state.sessionmaker.begin() as session:
        jobs = [Job(**{"created_at": T0 + timedelta(seconds=i), **row}) for i, row in enumerate(rows)]
        session.add_all(jobs)
        session.flush()
        return [j.id for j in jobs]


class TestJobs:
    def test_list_filters_and_pages(self, client):
        ids = insert_jobs(
            client,
            {"kind": "train", "status": "queued"},
            {"kind": "train", "status": "succeeded", "result": {"policy": "p", "version": 1}},
            {"kind": "evaluate", "status": "running"},
            {"kind": "collect", "status": "failed", "error": "boom"},
            {"kind": "train", "status": "succeeded"},
            {"kind": "dagger", "status": "cancelled"},
        )
        everything = client.get("/v1/jobs").json()
        assert everything["count"] == 6
        assert [j["id"] for j in everything["data"]] == ids[::-1]  # newest first
        succeeded = client.get("/v1/jobs", params={"status": "succeeded"}).json()
        assert succeeded["count"] == 2 and [j["id"] for j in succeeded["data"]] == [ids[4], ids[1]]
        train = client.get("/v1/jobs", params={"kind": "train"}).json()
        assert train["count"] == 3 and {j["kind"] for j in train["data"]} == {"train"}
        both = client.get("/v1/jobs", params={"kind": "train", "status": "queued"}).json()
        assert [j["id"] for j in both["data"]] == [ids[0]]
        page = client.get("/v1/jobs", params={"limit": 2, "offset": 1}).json()
        assert page["count"] == 6 and [j["id"] for j in page["data"]] == [ids[4], ids[3]]
        past = client.get("/v1/jobs", params={"offset": 10}).json()
        assert past == {"data": [], "count": 6}

    @pytest.mark.parametrize("query", ["status=done", "kind=sleep", "limit=501", "offset=-1"])
    def test_bad_filters(self, client, query):
        assert_problem(client.get(f"/v1/jobs?{query}"), 422, query.split("=")[0])

    def test_cancel_queued_job_at_once(self, client, cartpole):
        job = post(client, cartpole["id"]).json()
        r = client.post(f"/v1/jobs/{job['id']}/cancel")
        assert r.status_code == 200, r.text
        assert r.json()["status"] == "cancelled" and r.json()["finished_at"] is not None
        assert client.get(f"/v1/jobs/{job['id']}").json()["status"] == "cancelled"

    def test_cancel_running_job_is_requested(self, client):
        (job_id,) = insert_jobs(client, {"kind": "train", "status": "running"})
        r = client.post(f"/v1/jobs/{job_id}/cancel")
        assert r.status_code == 200 and r.json()["status"] == "running"
        with client.app.state.sessionmaker() as session:
            assert session.get(Job, job_id).cancel_requested is True

    @pytest.mark.parametrize("status", ["succeeded", "failed", "cancelled"])
    def test_cancel_finished_job_conflicts(self, client, status):
        (job_id,) = insert_jobs(client, {"kind": "train", "status": status})
        assert_problem(client.post(f"/v1/jobs/{job_id}/cancel"), 409, status)
        assert client.get(f"/v1/jobs/{job_id}").json()["status"] == status

    def test_cancel_unknown_job(self, client):
        assert_problem(client.post("/v1/jobs/nope/cancel"), 404, "nope")

    def test_curves_of_job_without_epochs(self, client, cartpole):
        job = post(client, cartpole["id"]).json()
        assert_problem(client.get(f"/v1/jobs/{job['id']}/curves.png"), 404, "epoch")
        (evaluation,) = insert_jobs(client, {"kind": "evaluate", "status": "succeeded"})
        assert_problem(client.get(f"/v1/jobs/{evaluation}/curves.png"), 404, "evaluate")
        assert_problem(client.get("/v1/jobs/nope/curves.png"), 404, "nope")

    @pytest.mark.parametrize("discrete", [False, True])
    def test_curves_png(self, client, discrete):
        from PIL import Image

        metrics = {
            "epoch": 5,
            "train_loss": [1.0, 0.6, 0.4, 0.3, 0.25],
            "val_loss": [1.1, 0.7, 0.5, 0.45, 0.44],
            "best_val_loss": 0.44,
        }
        if discrete:
            metrics |= {
                "train_accuracy": [0.5, 0.6, 0.7, 0.8, 0.85],
                "val_accuracy": [0.5, 0.55, 0.65, 0.7, 0.72],
            }
        (job_id,) = insert_jobs(client, {"kind": "train", "status": "running", "metrics": metrics})
        r = client.get(f"/v1/jobs/{job_id}/curves.png")
        assert r.status_code == 200, r.text
        assert r.headers["content-type"] == "image/png"
        assert r.content.startswith(b"\x89PNG\r\n\x1a\n")
        image = Image.open(io.BytesIO(r.content))
        image.load()
        width, height = image.size
        assert height == 400 and width == (1000 if discrete else 600)


class TestPolicyFamilies:
    @pytest.fixture
    def reacher(self, client) -> dict:
        return make_dataset(client, "reacher", env_id="Reacher-v5", kind="continuous", obs_dim=10, act_dim=2)

    @pytest.mark.parametrize("policy_type", [t for t in FAMILIES if FAMILIES[t].config.option_names()])
    def test_family_options_next_to_the_common_ones(self, client, reacher, policy_type):
        r = post(client, reacher["id"], config={"policy_type": policy_type, "max_steps": 5})
        assert r.status_code == 202, r.text
        config = r.json()["params"]["config"]
        assert config["policy_type"] == policy_type and config["max_steps"] == 5
        defaults = FAMILIES[policy_type].config().to_dict()
        assert {k: config[k] for k in defaults} == defaults  # every option of its own, at its default

    @pytest.mark.parametrize(
        ("config", "field"),
        [
            ({"policy_type": "transformer"}, "policy_type"),
            ({"chunk_size": 10}, "chunk_size"),  # an act option for the default mlp
            ({"policy_type": "gmm", "chunk_size": 10}, "chunk_size"),
            ({"policy_type": "act", "nll_beta": 0.5}, "nll_beta"),  # a gmm option
            ({"policy_type": "act", "chunk_size": 4, "execute_steps": 5}, "execute_steps"),
            ({"policy_type": "act", "ensemble_size": 3}, "ensemble_size"),
            ({"policy_type": "diffusion", "bound_actions": True}, "bound_actions"),
            ({"policy_type": "diffusion", "sampling_steps": 500}, "sampling_steps"),
        ],
    )
    def test_options_that_do_not_fit_the_family_are_refused_at_post(self, client, reacher, config, field):
        body = assert_problem(post(client, reacher["id"], config=config), 422, field)
        assert body["errors"][0]["loc"] == ["body", "config", field]
        assert job_count(client) == 0

    def test_continuous_families_refuse_discrete_datasets(self, client, cartpole):
        body = assert_problem(
            post(client, cartpole["id"], config={"policy_type": "diffusion"}), 422, "discrete"
        )
        assert body["errors"][0]["loc"] == ["body", "config", "policy_type"]
        assert job_count(client) == 0
