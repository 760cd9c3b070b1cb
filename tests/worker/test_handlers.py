"""The job handlers on a real database and store: jobs stored by earlier versions still run.

Each job row is written here as the routes of an earlier version stored it (a dict), then
run by ``run_job`` with the handler the worker's task uses, which parses it with its kind's
model (``app.schemas.job_params``).
"""

import pytest

from app.db.models import Job
from app.db.session import make_engine, make_sessionmaker
from app.schemas.job_params import CollectJobParams, EvaluateJobParams, TrainJobParams
from app.services.datasets import add_dataset, get_dataset, store_arrays
from app.services.policies import evaluations_of, get_version
from app.storage import LocalArtifactStore
from learning.envs.experts import get_expert
from learning.envs.rollout import collect
from tests.conftest import make_database
from worker.handlers import collect_demos, evaluate_policy, train_policy
from worker.runner import run_job

CARTPOLE = "CartPole-v1"
SMALL = {"hidden_dims": [16], "max_steps": 20, "batch_size": 32}
"""A config as stored before policy families (no policy_type): a few steps of a small MLP."""


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def database_url(request, tmp_path_factory):
    """A database of this module's own: these jobs commit datasets and policies, which the
    shared per-run database of the API tests must not see."""
    url, drop = make_database(request.param, tmp_path_factory.mktemp(f"handlers-{request.param}"))
    yield url
    drop()


@pytest.fixture
def env(settings_factory, tmp_path):
    settings = settings_factory()
    engine = make_engine(settings.database_url)
    factory = make_sessionmaker(engine)
    store = LocalArtifactStore(tmp_path / "artifacts")
    yield settings, factory, store
    engine.dispose()


@pytest.fixture
def dataset_id(env):
    _, factory, store = env
    demos = collect(get_expert(CARTPOLE), CARTPOLE, episodes=2, seed=0, max_steps=40)
    sha, size = store_arrays(store, demos)
    with factory.begin() as session:
        return add_dataset(session=session, demos=demos, name="expert", env_id=CARTPOLE, fmt="npz",
                           goal_dims=[], sha256=sha, size_bytes=size, arrays_sha256=sha, twin=None).id


def run(env, kind, params, handler) -> Job:
    settings, factory, store = env
    with factory.begin() as session:
        job = Job(kind=kind, params=params)
        session.add(job)
        session.flush()
        job_id = job.id
    run_job(job_id, handler, factory=factory, store=store, settings=settings)
    with factory() as session:
        job = session.get(Job, job_id)
        assert job is not None
        assert (job.status, job.error) == ("succeeded", None)
        return job


class TestJobsStoredBefore:
    def test_train_without_options_then_evaluate_without_execution(self, env, dataset_id):
        # a train job as stored before algorithm options (it had a "dagger" key instead)
        train = {"dataset_id": dataset_id, "policy_name": "old", "algorithm": "bc", "preset": None,
                 "env_id": CARTPOLE, "config": SMALL, "dagger": {}}
        assert run(env, "train", train, train_policy).result == {"policy": "old", "version": 1}
        _, factory, _ = env
        with factory() as session:
            version = get_version(session, "old", 1)
            assert (version.algorithm, version.config["preset"], version.config["hidden_dims"]) == (
                "bc", None, [16])
            version_id = version.id
        # an evaluation as stored before policy families: no execute_steps, temporal_ensemble
        evaluate = {"policy": "old", "version": 1, "policy_version_id": version_id, "env_id": CARTPOLE,
                    "episodes": 2, "seed": 0, "max_steps": 50}
        result = run(env, "evaluate", evaluate, evaluate_policy).result
        assert (result["episodes"], result["execution"], len(result["returns"])) == (2, None, 2)
        assert result["expert_return"] is not None and result["normalized_score"] is not None
        with factory() as session:
            [evaluation] = evaluations_of(session, get_version(session, "old", 1))
            assert evaluation["mean_return"] == result["mean_return"]

    def test_dagger_as_stored_today(self, env, dataset_id):
        dagger = {"dataset_id": dataset_id, "policy_name": "dg", "algorithm": "dagger", "preset": None,
                  "env_id": CARTPOLE, "config": SMALL,
                  "options": {"iterations": 2, "episodes_per_iteration": 1, "beta": 0.5}}
        job = run(env, "dagger", dagger, train_policy)
        assert [f["iteration"] for f in job.metrics["dagger"]] == [0, 1]
        assert job.result == {"policy": "dg", "version": 1}

    def test_collect_as_stored_today(self, env):
        params = {"name": "collected", "env_id": CARTPOLE, "episodes": 2, "seed": 3, "max_steps": 30}
        first = run(env, "collect", params, collect_demos).result
        again = run(env, "collect", params, collect_demos).result
        _, factory, _ = env
        with factory() as session:
            dataset = get_dataset(session, first["dataset_id"])
            assert (dataset.num_episodes, dataset.num_transitions, dataset.env_id) == (2, 60, CARTPOLE)
            assert first["mean_return"] == dataset.episode_return["mean"] == 30.0
            twin = get_dataset(session, again["dataset_id"])
            assert any(first["dataset_id"] in warning for warning in twin.warnings)  # same seeds, same bytes


class TestParamsRoundTrip:
    """What main stored before the models existed parses and serialises back to the same JSON."""

    @pytest.mark.parametrize(
        ("model", "stored"),
        [
            (TrainJobParams, {"dataset_id": "d", "policy_name": "p", "algorithm": "bco", "preset": "standard",
                              "env_id": CARTPOLE, "config": {"epochs": 3},
                              "options": {"exploration_episodes": 20, "iterations": 1}}),
            (TrainJobParams, {"dataset_id": "d", "policy_name": "p", "algorithm": "bc", "preset": None,
                              "env_id": None, "config": {}, "options": {}}),
            (EvaluateJobParams, {"policy": "p", "version": 2, "policy_version_id": 7, "env_id": CARTPOLE,
                                 "episodes": 20, "seed": 0, "max_steps": None, "execute_steps": 2,
                                 "temporal_ensemble": None}),
            (CollectJobParams, {"name": "n", "env_id": CARTPOLE, "episodes": 20, "seed": 0,
                                "max_steps": None}),
        ],
    )
    def test_same_json(self, model, stored):
        parsed = model.model_validate(stored).to_json()
        if model is TrainJobParams:
            assert parsed.pop("config") == TrainJobParams.model_validate(stored).config.to_dict()
            stored = {k: v for k, v in stored.items() if k != "config"}
        assert parsed == stored

    def test_dagger_row_without_options_gets_the_defaults(self):
        params = TrainJobParams.model_validate(
            {"dataset_id": "d", "policy_name": "p", "algorithm": "dagger", "env_id": CARTPOLE, "config": {}}
        )
        assert params.to_json()["options"] == {"iterations": 5, "episodes_per_iteration": 10, "beta": 0.5}
        assert params.kind == "dagger"


class TestKeptEpoch:
    """A family that keeps its best validation "selection" epoch (gmm: the served mode's error,
    not the NLL) stores that epoch; the learning curves mark it, not the lowest val_loss."""

    def test_gmm_job_marks_the_epoch_it_kept(self, env):
        from app.curves import curves_figure

        _, factory, store = env
        demos = collect(get_expert("Pendulum-v1"), "Pendulum-v1", episodes=4, seed=0, max_steps=60)
        sha, size = store_arrays(store, demos)
        with factory.begin() as session:
            dataset_id = add_dataset(session=session, demos=demos, name="pendulum", env_id="Pendulum-v1",
                                     fmt="npz", goal_dims=[], sha256=sha, size_bytes=size, arrays_sha256=sha,
                                     twin=None).id
        config = {"policy_type": "gmm", "hidden_dims": [32], "epochs": 12, "batch_size": 16, "num_modes": 3,
                  "keep_best": True}  # gmm keeps its last epoch by default
        train = {"dataset_id": dataset_id, "policy_name": "modes", "algorithm": "bc", "preset": None,
                 "env_id": "Pendulum-v1", "config": config, "options": {}}
        metrics = run(env, "train", train, train_policy).metrics
        val, best = metrics["val_loss"], metrics["best_epoch"]
        assert len(val) == metrics["epoch"] == 12 and 1 <= best <= 12
        assert metrics["best_val_loss"] == val[best - 1]  # the kept epoch's NLL, not the lowest
        assert best != min(range(12), key=val.__getitem__) + 1  # the NLL bottoms out elsewhere
        with factory() as session:
            assert get_version(session, "modes", 1).metrics["best_epoch"] == best
        figure = curves_figure(metrics, "gmm")
        [marker] = [line for line in figure.axes[0].get_lines() if line.get_label().startswith("kept")]
        assert marker.get_label() == f"kept (epoch {best})" and list(marker.get_xdata()) == [best, best]


def bc_job(dataset_id: str, name: str) -> dict:
    return {"dataset_id": dataset_id, "policy_name": name, "algorithm": "bc", "preset": None,
            "env_id": CARTPOLE, "config": SMALL, "options": {}}


class TestTrainingDevice:
    def test_a_job_says_which_device_trained_it(self, env, dataset_id):
        settings, factory, store = env
        cpu = (settings.model_copy(update={"device": "cpu"}), factory, store)
        job = run(cpu, "train", bc_job(dataset_id, "where"), train_policy)
        assert "trained on cpu" in job.metrics["notes"]

    def test_an_explicit_cuda_device_the_worker_lacks_fails_the_job(self, env, dataset_id, monkeypatch):
        import torch

        monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
        settings, factory, store = env
        cuda = settings.model_copy(update={"device": "cuda"})
        with factory.begin() as session:
            job = Job(kind="train", params=bc_job(dataset_id, "gpu"))
            session.add(job)
            session.flush()
            job_id = job.id
        run_job(job_id, train_policy, factory=factory, store=store, settings=cuda)
        with factory() as session:
            job = session.get(Job, job_id)
            assert job is not None and job.status == "failed"
            assert job.error.startswith("DeviceUnavailable: BCSERVE_DEVICE=cuda: no CUDA device in this")
