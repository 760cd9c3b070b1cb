"""Through the HTTP API and real worker processes: collect, train, evaluate, serve, survive."""

from __future__ import annotations

import io
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from bcserve_client import Client, Dataset, Job, NotFound
from tests.e2e.conftest import Service

pytestmark = pytest.mark.slow


def collect(service: Service, env_id: str, episodes: int, seed: int = 0) -> Dataset:
    with service.client() as client:
        started = client.datasets.collect(env_id, episodes, seed=seed)
        job = service.wait_job(started.id)
        assert job.status == "succeeded", job
        return client.datasets.get(job.result["dataset_id"])


def train(service: Service, dataset_id: str, policy: str, statuses: list | None = None, **config) -> Job:
    with service.client() as client:
        started = client.jobs.train(dataset_id, policy, config=config)
    if statuses is not None:
        statuses.append(started.status)
    return service.wait_job(started.id, statuses=statuses)


def evaluate(service: Service, policy: str, episodes: int = 20, **extra) -> dict:
    with service.client() as client:
        started = client.evaluations.create(policy, episodes=episodes, **extra)
    job = service.wait_job(started.id)
    assert job.status == "succeeded", job
    return job.result


def pool_children(pid: int) -> list[int]:
    path = Path(f"/proc/{pid}/task/{pid}/children")
    return [int(p) for p in path.read_text().split()] if path.exists() else []


def running_at_epoch(client: Client, job_id: str, epoch: int) -> Job | None:
    """The job once it is running at ``epoch`` or later; fails fast if it already ended."""
    job = client.jobs.get(job_id)
    if job.done:
        raise AssertionError(f"job ended before epoch {epoch}: {job.status} {job.error}")
    return job if job.status == "running" and job.metrics.get("epoch", 0) >= epoch else None


# Long enough (0.1-0.5 s an epoch on 2 busy cores) that a kill lands mid-training, short
# enough to finish well within the waits on a loaded machine.
LONG_TRAINING = {"epochs": 40, "hidden_dims": [256, 256]}


def random_episodes(count: int, *, length: int, obs_dim: int, num_actions: int, seed: int = 0) -> list:
    """JSON episodes of random observations and discrete actions."""
    rng = np.random.default_rng(seed)
    return [{"observations": rng.normal(size=(length, obs_dim)).tolist(),
             "actions": rng.integers(0, num_actions, length).tolist()} for _ in range(count)]


def wait_for(predicate, timeout: float = 120, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


class TestEmbeddedBroker:
    def test_job_goes_queued_running_succeeded(self, embedded_service):
        episodes = random_episodes(6, length=40, obs_dim=3, num_actions=3)
        with embedded_service.client() as client:
            dataset = client.datasets.create("e", episodes)
        statuses: list = []
        job = train(embedded_service, dataset.id, "embedded", statuses, epochs=1000,
                    hidden_dims=[256, 256], batch_size=32)  # a few seconds: "running" is seen
        assert job.status == "succeeded", job
        assert statuses == ["queued", "running", "succeeded"], statuses
        assert job.result == {"policy": "embedded", "version": 1}
        assert len(job.metrics["val_accuracy"]) == job.metrics["epoch"]


class TestRedisBroker:
    def test_cartpole_collect_train_evaluate(self, redis_service):
        dataset = collect(redis_service, "CartPole-v1", episodes=10)
        print(f"\nCartPole expert demos: {dataset.num_episodes} episodes, "
              f"mean return {dataset.episode_return['mean']:.1f}")
        statuses: list = []
        job = train(redis_service, dataset.id, "cartpole", statuses, epochs=100)
        assert job.status == "succeeded", job
        assert statuses[0] == "queued" and statuses[-2:] == ["running", "succeeded"], statuses
        result = evaluate(redis_service, "cartpole", episodes=20, seed=100)
        print(f"CartPole BC (10 demos): mean return {result['mean_return']:.1f} "
              f"± {result['std_return']:.1f}, normalized {result['normalized_score']:.3f}, "
              f"success {result['success_rate']:.2f}")
        assert result["mean_return"] >= 475
        assert len(result["returns"]) == 20
        again = evaluate(redis_service, "cartpole", episodes=20, seed=100)
        assert again["returns"] == result["returns"]  # same seed, same result
        with redis_service.client() as client:
            version = client.policies.version("cartpole", 1)
            png = client.jobs.curves(job.id)
        assert version.evaluations[0]["mean_return"] == result["mean_return"]
        assert png[:4] == b"\x89PNG"

    def test_inverted_pendulum_narrow_lqr_data(self, redis_service):
        dataset = collect(redis_service, "InvertedPendulum-v5", episodes=10)
        job = train(redis_service, dataset.id, "pendulum", epochs=30)
        assert job.status == "succeeded", job
        result = evaluate(redis_service, "pendulum", episodes=20, seed=100)
        print(f"\nInvertedPendulum BC (10 LQR demos): mean return {result['mean_return']:.1f}, "
              f"min {result['min_return']:.1f}")
        assert result["mean_return"] >= 950

    def test_promote_rollback_predict(self, redis_service):
        dataset = collect(redis_service, "CartPole-v1", episodes=3, seed=7)
        for _ in range(2):
            job = train(redis_service, dataset.id, "served", epochs=5, ensemble_size=3)
            assert job.status == "succeeded", job
        obs = [0.01, 0.0, 0.02, 0.0]
        with redis_service.client() as client:
            assert client.policies.predict("served", obs).version == 2  # latest
            client.policies.set_alias("served", "production", 1)
            answer = client.policies.predict("served", obs)
            assert answer.version == 1
            assert set(answer.raw["uncertainty"]) == {"probabilities", "entropy", "agreement"}
            client.policies.set_alias("served", "production", 2)
            assert client.policies.predict("served", obs).version == 2
            client.policies.delete_alias("served", "production")
            listed = {p.name: p for p in client.policies.list()}
        assert (listed["served"].latest_version, listed["served"].aliases) == (2, {})

    def test_diffusion_trains_in_the_worker_evaluates_and_serves_chunks(self, redis_service):
        dataset = collect(redis_service, "Pendulum-v1", episodes=2, seed=3)
        config = {"policy_type": "diffusion", "hidden_dims": [32], "max_steps": 20, "horizon": 4}
        job = train(redis_service, dataset.id, "chunks", **config)
        assert job.status == "succeeded", job
        result = evaluate(redis_service, "chunks", episodes=2, seed=5, max_steps=12)
        assert len(result["returns"]) == 2 and np.isfinite(result["returns"]).all()
        obs, past = [1.0, 0.0, 0.1], [[0.99, 0.1, 0.2]]  # default history: 1 past observation
        with redis_service.http() as http:
            assert http.get("/v1/policies/chunks/versions/1").json()["policy_type"] == "diffusion"
            ask = {"policy": "chunks", "observations": [obs, obs], "history": [past, past], "seed": 9}
            first, again = (http.post("/v1/predict", json=ask) for _ in range(2))
            assert first.status_code == 200, first.text
            body = first.json()
            assert np.asarray(body["action_chunks"]).shape == (2, 4, 1)
            assert body["actions"] == [chunk[0] for chunk in body["action_chunks"]]
            assert body == again.json()  # same seed, same samples
            assert len(body["uncertainty"]["std"]) == 2
            wrong = http.post("/v1/predict", json={**ask, "history": [past * 2, past * 2]})
            assert wrong.status_code == 422 and "history" in wrong.json()["detail"], wrong.text

    def test_bco_from_observations_only(self, redis_service):
        expert = collect(redis_service, "CartPole-v1", episodes=10, seed=50)
        with redis_service.client() as client:
            raw = client.datasets.download(expert.id)
            with np.load(io.BytesIO(raw), allow_pickle=False) as arrays:
                kept = {k: arrays[k] for k in ("observations", "next_observations", "episode_ids")}
            buf = io.BytesIO()
            np.savez(buf, **kept)
            observed = client.datasets.upload(buf.getvalue(), "observed", env_id="CartPole-v1",
                                              filename="obs.npz")
            assert observed.action["type"] == "none"
            started = client.jobs.train(observed.id, "bco", algorithm="bco", env_id="CartPole-v1",
                                        config={"epochs": 20, "hidden_dims": [64, 64]})
        job = redis_service.wait_job(started.id)
        assert job.status == "succeeded", job
        result = evaluate(redis_service, "bco", episodes=10, seed=100)
        print(f"\nCartPole BCO (10 observation-only demos): mean return {result['mean_return']:.1f}")
        assert result["mean_return"] >= 450

    def test_dagger_from_one_demonstration_killed_and_resumed(self, redis_service):
        one = collect(redis_service, "CartPole-v1", episodes=1, seed=60)
        with redis_service.client() as client:
            started = client.jobs.train(one.id, "dagger", algorithm="dagger", env_id="CartPole-v1",
                                        config={"max_steps": 400, "hidden_dims": [64, 64]},
                                        options={"iterations": 4, "episodes_per_iteration": 4})
            assert started.kind == "dagger"

            def two_iterations_done():
                job = started.refresh()
                assert not job.done, job
                return len(job.metrics.get("dagger", [])) >= 2

            wait_for(two_iterations_done, what="two DAgger iterations")
            for pid in pool_children(redis_service.workers[-1].pid):  # the job's process dies
                os.kill(pid, signal.SIGKILL)
        job = redis_service.wait_job(started.id)
        assert job.status == "succeeded", job
        assert job.attempts == 2
        (resumed_at,) = job.metrics["resumed_at_iteration"]
        assert resumed_at >= 2  # after its last finished iteration, not from iteration 0
        rounds = job.metrics["dagger"]
        assert [x["iteration"] for x in rounds] == [0, 1, 2, 3]
        assert rounds[-1]["transitions"] > rounds[0]["transitions"]
        result = evaluate(redis_service, "dagger", episodes=10, seed=100)
        print(f"\nCartPole DAgger (1 demo, 4 iterations): mean return {result['mean_return']:.1f}, "
              f"dataset {rounds[0]['transitions']} -> {rounds[-1]['transitions']} transitions")
        assert result["mean_return"] >= 475

    def test_cancel_running_job(self, redis_service):
        dataset = collect(redis_service, "CartPole-v1", episodes=5, seed=3)
        with redis_service.client() as client:
            job = client.jobs.train(dataset.id, "cancelled", config={"epochs": 5000})
            wait_for(lambda: job.refresh().status == "running", what="running")
            asked = time.monotonic()
            job.cancel()
        final = redis_service.wait_job(job.id, timeout=30)
        assert final.status == "cancelled"
        assert time.monotonic() - asked < 10
        with redis_service.client() as client, pytest.raises(NotFound):
            client.policies.get("cancelled")

    def test_worker_failure_is_readable(self, redis_service):
        dataset = collect(redis_service, "CartPole-v1", episodes=2, seed=11)
        store = Path(redis_service.env["BCSERVE_DATA_DIR"]) / "artifacts"
        # the canonical arrays vanish (a disk fault): the job must fail, not hang in running
        from app.db.models import Dataset as DatasetRow
        from app.db.session import make_engine, make_sessionmaker

        engine = make_engine(redis_service.env["BCSERVE_DATABASE_URL"])
        with make_sessionmaker(engine)() as session:
            sha = session.get(DatasetRow, dataset.id).arrays_sha256
        engine.dispose()
        (store / sha[:2] / sha[2:4] / sha).unlink()
        job = train(redis_service, dataset.id, "broken", epochs=2)
        assert job.status == "failed"
        assert job.error and "Traceback" not in job.error

    def test_sigkill_mid_training_resumes_and_finishes_once(self, redis_service):
        dataset = collect(redis_service, "CartPole-v1", episodes=10, seed=20)
        with redis_service.client() as client:
            job = client.jobs.train(dataset.id, "survivor", config=LONG_TRAINING)
            before = wait_for(lambda: running_at_epoch(client, job.id, 5), what="a few epochs")
            worker = redis_service.workers[-1]
            children = pool_children(worker.pid)
            assert children, "the prefork worker has a pool process"
            for pid in children:
                os.kill(pid, signal.SIGKILL)
        final = redis_service.wait_job(job.id, timeout=300)
        assert final.status == "succeeded", (final, redis_service.logs())
        assert final.attempts == 2
        epochs = LONG_TRAINING["epochs"]
        assert final.metrics["epoch"] == epochs
        assert len(final.metrics["train_loss"]) == epochs
        (resumed_at,) = final.metrics["resumed_at_epoch"]
        assert 1 < resumed_at < epochs  # continued from a checkpoint, not from epoch 1
        print(f"\nkilled after epoch {before.metrics['epoch']}, resumed at epoch {resumed_at}, "
              f"finished at {epochs}")
        with redis_service.client() as client:
            versions = client.policies.versions("survivor")
        assert [v.job_id for v in versions] == [job.id]

    def test_whole_worker_killed_and_restarted_at_once_finishes(self, redis_service):
        dataset = collect(redis_service, "CartPole-v1", episodes=10, seed=40)
        with redis_service.client() as client:
            job = client.jobs.train(dataset.id, "phoenix", config=LONG_TRAINING)
            wait_for(lambda: running_at_epoch(client, job.id, 3), what="a few epochs")
        redis_service.kill_worker(redis_service.workers[-1])
        redis_service.start_worker()  # at once: its reaper re-sends the job once it is silent
        final = redis_service.wait_job(job.id, timeout=300)
        assert final.status == "succeeded", (final, redis_service.logs())
        assert final.attempts == 2
        with redis_service.client() as client:
            versions = client.policies.versions("phoenix")
        assert [v.job_id for v in versions] == [job.id]
