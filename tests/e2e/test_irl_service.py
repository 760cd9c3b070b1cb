"""Inverse RL through the HTTP API and a real worker: a tiny airl job on two Pendulum-v1
expert episodes stores its learned reward with the version; it is downloaded and scored, and
an ``rl`` job trains a fresh policy on it alone, with no dataset. Sizes are for plumbing, not
quality (``benchmarks/irl_quality.py`` measures that)."""

from __future__ import annotations

import time

import numpy as np
import onnxruntime as ort
import pytest

from bcserve_client.errors import NotFound
from learning.irl.reward import LearnedReward
from tests.e2e.test_service import collect

pytestmark = pytest.mark.slow

TINY = {"env_steps": 1000, "random_steps": 200, "round_steps": 500, "rl_batch_size": 32}
"""Two rounds of 500 env steps, small SAC batches."""
CONFIG = {"hidden_dims": [16]}


def test_airl_reward_is_served_and_rl_trains_on_it(embedded_service):
    service = embedded_service
    dataset = collect(service, "Pendulum-v1", 2)
    with service.client() as client:
        started = client.jobs.train(dataset.id, "pend-airl", algorithm="airl", env_id="Pendulum-v1",
                                    config=CONFIG, options={**TINY, "disc_updates": 5, "demo_batch": 32})
        job = service.wait_job(started.id)
        assert job.status == "succeeded", f"{job.error}\n{service.logs()}"
        rows = job.metrics["irl"]
        assert [r["env_steps"] for r in rows] == [500, 1000] and job.progress == 1.0
        assert all(0 <= r["disc_accuracy"] <= 1 and r["true_return"] is not None for r in rows)
        version = client.policies.version("pend-airl", job.result["version"])
        assert version.algorithm == "airl" and version.reward is not None
        assert (version.reward["kind"], version.reward["state_only"], version.reward["env_id"]) == (
            "airl", True, "Pendulum-v1")

        data = client.policies.reward("pend-airl")
        config = client.policies.reward("pend-airl", format="json").decode()
        reward = LearnedReward.from_files(data, config)
        obs = np.random.default_rng(0).normal(size=(8, 3)).astype(np.float32)
        scored = client.rewards.scores("pend-airl", obs, next_observations=obs[::-1])
        np.testing.assert_allclose(scored.rewards, reward.score(obs)["rewards"], rtol=1e-5, atol=1e-6)
        assert scored.shaped is not None and scored.shaped.shape == (8,)
        assert client.jobs.curves(job.id).startswith(b"\x89PNG")

        started = client.jobs.train(None, "pend-rl", algorithm="rl", env_id="Pendulum-v1",
                                    reward=("pend-airl", None), config=CONFIG, options=TINY)
        assert started.params["reward"] == {"policy": "pend-airl", "version": version.version}
        job = service.wait_job(started.id)
        assert job.status == "succeeded", f"{job.error}\n{service.logs()}"
        assert all(r["disc_accuracy"] is None for r in job.metrics["irl"])  # rl: no discriminator
        retrained = client.policies.version("pend-rl", job.result["version"])
        assert (retrained.algorithm, retrained.dataset_id, retrained.reward) == ("rl", None, None)
        assert (retrained.observation_dim, retrained.action["dim"]) == (3, 1)
        actions = client.policies.predict("pend-rl", obs).actions  # an ordinary version: served
        assert actions.shape == (8, 1) and np.all(np.abs(actions) <= 2.0)
        evaluated = service.wait_job(client.evaluations.create("pend-rl", episodes=2).id)
        assert evaluated.status == "succeeded", evaluated.error
        # normalised by the demonstrations its reward was learnt from (it has no dataset of its own)
        assert evaluated.result["expert_return"] == pytest.approx(dataset.episode_return["mean"])
        assert evaluated.result["normalized_score"] is not None


def test_airl_job_is_promoted_exported_and_a_long_one_cancelled(embedded_service):
    """An airl version is an ordinary version (alias, ONNX); a long airl job stops on cancel."""
    service = embedded_service
    dataset = collect(service, "Pendulum-v1", 2)
    with service.client() as client:
        started = client.jobs.train(dataset.id, "pend-airl-life", algorithm="airl", env_id="Pendulum-v1",
                                    config=CONFIG, options={**TINY, "disc_updates": 5, "demo_batch": 32})
        job = service.wait_job(started.id)
        assert job.status == "succeeded", f"{job.error}\n{service.logs()}"
        client.policies.set_alias("pend-airl-life", "production", job.result["version"])
        obs = np.zeros((3, 3), np.float32)
        assert client.policies.predict("pend-airl-life", obs).version == job.result["version"]
        onnx = client.policies.artifact("pend-airl-life", "production", format="onnx")
        session = ort.InferenceSession(onnx, providers=["CPUExecutionProvider"])
        np.testing.assert_allclose(session.run(["actions"], {"observations": obs})[0],
                                   client.policies.predict("pend-airl-life", obs).actions, atol=1e-5)

        long = client.jobs.train(dataset.id, "pend-airl-long", algorithm="airl", env_id="Pendulum-v1",
                                 config=CONFIG, options={**TINY, "env_steps": 500_000})
        deadline = time.monotonic() + 120
        while client.jobs.get(long.id).metrics.get("env_steps", 0) < 500:
            assert time.monotonic() < deadline, f"the long airl job made no progress\n{service.logs()}"
            time.sleep(0.2)
        client.jobs.cancel(long.id)
        ended = service.wait_job(long.id, timeout=60)
        assert ended.status == "cancelled" and ended.metrics["env_steps"] < 500_000
        with pytest.raises(NotFound):  # a cancelled job publishes no version
            client.policies.versions("pend-airl-long")
