"""bcserve_client's learned rewards against a real API process: download, score, rl requests."""

from __future__ import annotations

import json

import numpy as np
import pytest
from safetensors import safe_open

from bcserve_client import InvalidInput, NotFound, RewardScores
from learning.data.demonstrations import ActionSpec
from learning.irl.reward import LearnedReward, RewardSpec
from tests.client.conftest import ADMIN, READ, register

ARM = ActionSpec("continuous", 2, None, [-1.0, -1.0], [1.0, 1.0])
OBS = np.random.default_rng(4).normal(size=(5, 5)).astype(np.float32)


@pytest.fixture(scope="module")
def reward(server, policies) -> LearnedReward:
    """Policy "irl" v1: the arm policy with an AIRL state-only reward, registered as a job would."""
    made = LearnedReward(RewardSpec(kind="airl", observation_dim=5, action=ARM, hidden_dims=(8,)))
    data_dir = server.env["BCSERVE_DATA_DIR"]
    register(server.env["BCSERVE_DATABASE_URL"], f"file://{data_dir}/artifacts", "irl", policies["arm"],
             reward=made)
    return made


def test_score_matches_the_reward_in_process(server, reward):
    with server.client(READ) as client:  # read keys may score
        rewards = client.rewards.score("irl", OBS)
        assert rewards.dtype == np.float32 and rewards.shape == (5,)
        np.testing.assert_allclose(rewards, reward.score(OBS)["rewards"], rtol=1e-6)
        answer = client.rewards.scores("irl", OBS, next_observations=OBS[::-1], version=1)
        assert isinstance(answer, RewardScores) and answer.version == 1
        np.testing.assert_allclose(answer.shaped, reward.score(OBS, None, OBS[::-1])["shaped"],
                                   rtol=1e-5, atol=1e-6)
        assert client.policies.version("irl", 1).reward["kind"] == "airl"
        assert client.policies.version("arm", 1).reward is None


def test_download_is_one_file_that_rebuilds_the_reward(server, reward, tmp_path):
    with server.client(READ) as client:
        data = client.policies.reward("irl")  # production, else the latest
        spec = json.loads(client.policies.reward("irl", 1, format="json"))
    path = tmp_path / "irl.safetensors"
    path.write_bytes(data)
    with safe_open(str(path), "np") as f:
        config = f.metadata()["bcserve_reward_config"]
    assert json.loads(config) == spec
    np.testing.assert_array_equal(LearnedReward.from_files(data, config).score(OBS)["rewards"],
                                  reward.score(OBS)["rewards"])


def test_errors_carry_the_problem(server, reward):
    with server.client() as client:
        with pytest.raises(NotFound, match="no learned reward"):
            client.rewards.score("arm", OBS)
        with pytest.raises(NotFound, match="no learned reward"):
            client.policies.reward("arm", 1)
        with pytest.raises(InvalidInput, match=r"observations\[0\]: expected 5 numbers, got 4") as caught:
            client.rewards.score("irl", OBS[:, :4])
        assert caught.value.problem["errors"][0]["loc"] == ["body", "observations", 0]



class TestCli:
    """``bcserve reward get|score`` as a person types them, against the same API process."""

    def cli(self, server, *args: str):  # type: ignore[no-untyped-def]
        from tests.e2e.test_cli import run_cli

        return run_cli("reward", *args, BCSERVE_URL=server.url, BCSERVE_API_KEY=READ)

    def test_get_writes_the_file_and_score_reads_npy_and_json(self, server, reward, tmp_path):
        out = tmp_path / "r.safetensors"
        got = self.cli(server, "get", "irl", "-o", str(out))
        assert got.returncode == 0, got.stderr
        assert got.stdout.startswith(f"wrote the reward of irl@1 (safetensors, {out.stat().st_size:,} bytes)")
        with safe_open(str(out), "np") as f:
            config = f.metadata()["bcserve_reward_config"]
        expected = reward.score(OBS)["rewards"]
        rebuilt = LearnedReward.from_files(out.read_bytes(), config)
        np.testing.assert_array_equal(rebuilt.score(OBS)["rewards"], expected)
        np.save(tmp_path / "obs.npy", OBS)
        (tmp_path / "next.json").write_text(json.dumps(OBS[::-1].tolist()))
        scored = self.cli(server, "score", "irl", "--observations", str(tmp_path / "obs.npy"),
                          "--next-observations", str(tmp_path / "next.json"), "--version", "1",
                          "-o", str(tmp_path / "rewards.npy"), "--json")
        assert scored.returncode == 0, scored.stderr
        answer = json.loads(scored.stdout)
        assert answer["version"] == 1 and len(answer["shaped"]) == 5
        np.testing.assert_allclose(answer["rewards"], expected, rtol=1e-6)
        np.testing.assert_allclose(np.load(tmp_path / "rewards.npy"), expected, rtol=1e-6)
        people = self.cli(server, "score", "irl", "--observations", json.dumps(OBS[:2].tolist()))
        assert people.returncode == 0 and people.stdout.splitlines()[0] == "irl@1"
        assert people.stdout.splitlines()[1].split() == ["ROW", "REWARD"]

    def test_errors_are_one_line(self, server, reward, tmp_path):
        missing = self.cli(server, "get", "arm", "--version", "1", "-o", str(tmp_path / "x"))
        assert missing.returncode == 1 and "no learned reward" in missing.stderr
        assert len(missing.stderr.strip().splitlines()) == 1 and not (tmp_path / "x").exists()
        bad = self.cli(server, "score", "irl", "--observations", "[[1, 2]]")
        assert bad.returncode == 1 and "observations[0]: expected 5 numbers, got 2" in bad.stderr
        unreadable = self.cli(server, "score", "irl", "--observations", str(tmp_path / "none.npy"))
        assert unreadable.returncode == 2 and "cannot read" in unreadable.stderr

    def test_train_rl_sends_the_reward_reference(self, server, reward):
        from tests.e2e.test_cli import run_cli

        train = ("train", "--policy", "again", "--algorithm", "rl", "--env-id", "Pendulum-v1")
        refused = run_cli(*train, "--reward", "arm@1", BCSERVE_URL=server.url, BCSERVE_API_KEY=ADMIN)
        assert refused.returncode == 1 and "policy 'arm' version 1 has no learned reward" in refused.stderr
        missing = run_cli(*train, BCSERVE_URL=server.url, BCSERVE_API_KEY=ADMIN)
        assert missing.returncode == 1 and "needs reward" in missing.stderr


def test_rl_request_names_the_reward(server, reward):
    """The broker is away in this server: a well-formed rl job is refused with 503 only after
    its checks, so a bad one still gets its 4xx."""
    with server.client() as client:
        with pytest.raises(InvalidInput, match="no learned reward"):
            client.jobs.train(None, "again", algorithm="rl", env_id="Pendulum-v1", reward=("arm", 1))
        with pytest.raises(InvalidInput, match="needs dataset_id"):
            client.jobs.train(None, "again")
