"""Jobs through a full disk and over corrupted artifacts, on an 8 MB tmpfs.

A checkpoint that cannot be stored does not stop training (the job's metrics count it); a job
fails only when its result cannot be stored, naming the volume; a job whose database filled
while it ran completes on its next delivery once space is back. A corrupted checkpoint is
discarded (the job starts over); corrupted dataset arrays or weights fail the job, quarantined.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from sqlalchemy import func, select

from app.db.models import Dataset, Evaluation, Job, PolicyVersion
from app.db.session import make_engine, make_sessionmaker
from app.services.datasets import add_dataset, store_arrays
from app.storage import open_store, shard
from learning.envs.experts import get_expert
from learning.envs.rollout import collect
from tests.conftest import make_database
from tests.faults import fill, flip_byte, tmpfs
from worker.handlers import collect_demos, evaluate_policy, train_policy
from worker.runner import run_job

CARTPOLE = "CartPole-v1"


@pytest.fixture(scope="module")
def database_url():
    """Not used: each test makes its database where its disk is (the conftest fixture is per backend)."""
    return ""


def _env(settings_factory, root: Path, database_url: str, **overrides):
    settings = settings_factory(data_dir=root / "var", database_url=database_url, min_free_mb=0, **overrides)
    settings.ensure_dirs()
    engine = make_engine(settings.database_url)
    return settings, engine, make_sessionmaker(engine), open_store(settings.artifact_url, settings.data_dir)


def _dataset(factory, store) -> str:
    demos = collect(get_expert(CARTPOLE), CARTPOLE, episodes=2, seed=0, max_steps=60)
    sha, size = store_arrays(store, demos)
    with factory.begin() as session:
        return add_dataset(session=session, demos=demos, name="expert", env_id=CARTPOLE, fmt="npz",
                           goal_dims=[], sha256=sha, size_bytes=size, arrays_sha256=sha, twin=None).id


def _job(factory, kind: str, params: dict, **fields) -> str:
    with factory.begin() as session:
        job = Job(kind=kind, params=params, **fields)
        session.add(job)
        session.flush()
        return job.id


def _get(factory, job_id: str) -> Job:
    with factory() as session:
        return session.get_one(Job, job_id)


TRAIN = {"hidden_dims": [16], "epochs": 6, "batch_size": 32}


def _train_params(dataset_id: str) -> dict:
    return {"dataset_id": dataset_id, "policy_name": "p", "algorithm": "bc", "config": TRAIN}


def test_checkpoints_on_a_full_disk_are_skipped_and_the_job_fails_on_its_result(settings_factory, tmp_path):
    url, _ = make_database("sqlite", tmp_path)  # the database is elsewhere: failures are recorded
    with tmpfs(tmp_path / "disk") as root:
        settings, engine, factory, store = _env(settings_factory, root, url, checkpoint_every_s=0)
        dataset_id = _dataset(factory, store)
        job_id = _job(factory, "train", _train_params(dataset_id))

        def train_on_a_full_disk(ctx):
            fill(root)
            return train_policy(ctx)

        run_job(job_id, train_on_a_full_disk, factory=factory, store=store, settings=settings)
        job = _get(factory, job_id)
        assert job.status == "failed"
        assert job.error.startswith(f"no space left on {root} (data)"), job.error
        assert job.metrics["epoch"] == TRAIN["epochs"]  # trained to the end through the failures
        assert job.metrics["checkpoints_failed"] >= TRAIN["epochs"] - 1
        assert job.metrics["checkpoint_error"].startswith(f"no space left on {root}")
        assert job.checkpoint_sha256 is None
        with factory() as session:
            assert session.scalar(select(func.count()).select_from(PolicyVersion)) == 0
        assert list(store.tmp_dir.glob("upload-*")) == []  # no half-written checkpoint or weights

        (root / "filler").unlink()  # space back: a resubmit completes
        again = _job(factory, "train", _train_params(dataset_id))
        run_job(again, train_policy, factory=factory, store=store, settings=settings)
        assert _get(factory, again).status == "succeeded"
        engine.dispose()


def test_an_evaluation_whose_database_fills_completes_on_redelivery(settings_factory, tmp_path):
    with tmpfs(tmp_path / "disk") as root:
        url, _ = make_database("sqlite", root)  # SQLite on the disk that fills
        settings, engine, factory, store = _env(
            settings_factory, root, url, heartbeat_every_s=0.05, stale_job_after_s=0.1
        )
        dataset_id = _dataset(factory, store)
        train = _job(factory, "train", _train_params(dataset_id))
        run_job(train, train_policy, factory=factory, store=store, settings=settings)
        number = _get(factory, train).result["version"]
        with factory() as session:
            version_id = session.scalar(select(PolicyVersion.id).where(PolicyVersion.version == number))
        params = {"policy_version_id": version_id, "policy": "p", "version": number, "env_id": CARTPOLE,
                  "episodes": 3, "seed": 0, "max_steps": 50}
        job_id = _job(factory, "evaluate", params)

        def evaluate_on_a_full_disk(ctx):
            fill(root)
            return evaluate_policy(ctx)

        run_job(job_id, evaluate_on_a_full_disk, factory=factory, store=store, settings=settings)
        with factory() as session:
            assert session.scalar(select(func.count()).select_from(Evaluation)) == 0
        assert _get(factory, job_id).status != "succeeded"  # nothing could be written, not even "failed"

        (root / "filler").unlink()  # space back: the reaper's redelivery completes it
        time.sleep(0.2)  # its heartbeat has stopped: the job is stale
        run_job(job_id, evaluate_policy, factory=factory, store=store, settings=settings)
        job = _get(factory, job_id)
        assert (job.status, job.error, job.attempts) == ("succeeded", None, 2)
        with factory() as session:
            assert session.scalar(select(func.count()).select_from(Evaluation)) == 1
        engine.dispose()


def test_a_corrupted_checkpoint_is_discarded_and_training_starts_over(settings_factory, tmp_path):
    url, _ = make_database("sqlite", tmp_path)
    settings, engine, factory, store = _env(settings_factory, tmp_path, url)
    dataset_id = _dataset(factory, store)
    checkpoint = store.put_bytes(b"a checkpoint of an earlier delivery" * 100)
    flip_byte(store.root / shard(checkpoint))
    job_id = _job(factory, "train", _train_params(dataset_id), checkpoint_sha256=checkpoint)
    run_job(job_id, train_policy, factory=factory, store=store, settings=settings)
    job = _get(factory, job_id)
    assert (job.status, job.error) == ("succeeded", None)
    assert job.metrics["checkpoint_discarded"] == f"{checkpoint}: corrupted"
    assert "resumed_at_epoch" not in job.metrics
    assert store.is_quarantined(checkpoint)
    engine.dispose()


def test_corrupted_dataset_arrays_fail_the_training_job(settings_factory, tmp_path):
    url, _ = make_database("sqlite", tmp_path)
    settings, engine, factory, store = _env(settings_factory, tmp_path, url)
    dataset_id = _dataset(factory, store)
    with factory() as session:
        arrays = session.get_one(Dataset, dataset_id).arrays_sha256
    flip_byte(store.root / shard(arrays))
    job_id = _job(factory, "train", _train_params(dataset_id))
    run_job(job_id, train_policy, factory=factory, store=store, settings=settings)
    job = _get(factory, job_id)
    assert job.status == "failed" and f"artifact {arrays} is corrupted" in job.error, job.error
    assert store.is_quarantined(arrays) and not store.exists(arrays)
    engine.dispose()


def test_a_collection_that_cannot_store_its_arrays_fails_naming_the_volume(settings_factory, tmp_path):
    url, _ = make_database("sqlite", tmp_path)
    with tmpfs(tmp_path / "disk") as root:
        settings, engine, factory, store = _env(settings_factory, root, url)
        params = {"name": "c", "env_id": CARTPOLE, "episodes": 2, "seed": 0, "max_steps": 60}
        job_id = _job(factory, "collect", params)

        def collect_on_a_full_disk(ctx):
            fill(root)
            return collect_demos(ctx)

        run_job(job_id, collect_on_a_full_disk, factory=factory, store=store, settings=settings)
        job = _get(factory, job_id)
        assert job.status == "failed" and job.error.startswith(f"no space left on {root} (data)"), job.error
        with factory() as session:
            assert session.scalar(select(func.count()).select_from(Dataset)) == 0
        assert list(store.tmp_dir.glob("upload-*")) == [] and list(store.root.glob("??/??/*")) == []
        engine.dispose()
