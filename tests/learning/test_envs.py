"""Supported environments: descriptions, action specs and the unknown-id error."""

import pytest

from learning.data.demonstrations import ActionSpec
from learning.envs.registry import (
    CANDIDATE_ENV_IDS,
    SUCCESS_RULES,
    UnknownEnvError,
    action_spec,
    describe_env,
    list_envs,
    make_env,
    supported_env_ids,
)

CLASSIC = ["CartPole-v1", "Acrobot-v1", "MountainCar-v0", "MountainCarContinuous-v0", "Pendulum-v1"]
MUJOCO_REQUIRED = ["InvertedPendulum-v5", "Reacher-v5"]


class TestSupportedIds:
    def test_classic_control_and_expert_mujoco_envs_are_supported(self):
        assert set(CLASSIC + MUJOCO_REQUIRED) <= set(supported_env_ids())

    def test_supported_ids_are_candidates_in_catalogue_order(self):
        ids = supported_env_ids()
        assert list(ids) == [i for i in CANDIDATE_ENV_IDS if i in ids]


class TestDescribeEnv:
    def test_keys(self):
        d = describe_env("CartPole-v1")
        assert set(d) == {
            "id",
            "observation",
            "action",
            "max_episode_steps",
            "has_expert",
            "success_rule",
            "images",
        }
        assert d["images"] == {}  # a state env has no cameras
        assert set(d["observation"]) == {"dim", "low", "high"}
        assert set(d["action"]) == set(ActionSpec("discrete").to_dict())

    def test_discrete(self):
        d = describe_env("CartPole-v1")
        assert d["action"] == {
            "type": "discrete",
            "dim": 1,
            "num_actions": 2,
            "low": None,
            "high": None,
        }
        assert d["observation"]["dim"] == 4
        assert d["max_episode_steps"] == 500
        assert d["has_expert"] is True
        assert "time limit" in d["success_rule"]

    def test_infinite_observation_entries_are_null(self):
        low = describe_env("CartPole-v1")["observation"]["low"]
        assert low[0] == pytest.approx(-4.8) and low[1] is None

    def test_continuous_mujoco(self):
        d = describe_env("InvertedPendulum-v5")
        assert d["action"] == {
            "type": "continuous",
            "dim": 1,
            "num_actions": None,
            "low": [-3.0],
            "high": [3.0],
        }
        assert d["observation"] == {"dim": 4, "low": None, "high": None}
        assert d["max_episode_steps"] == 1000

    def test_env_without_expert_or_rule(self):
        if "HalfCheetah-v5" not in supported_env_ids():
            pytest.skip("HalfCheetah-v5 does not construct here")
        d = describe_env("HalfCheetah-v5")
        assert d["has_expert"] is False and d["success_rule"] is None

    def test_returned_dict_is_a_copy(self):
        describe_env("Pendulum-v1")["action"]["low"].append(99.0)
        assert describe_env("Pendulum-v1")["action"]["low"] == [-2.0]

    def test_every_rule_names_a_candidate(self):
        assert set(SUCCESS_RULES) <= set(CANDIDATE_ENV_IDS)


def test_list_envs_describes_every_supported_env():
    assert [d["id"] for d in list_envs()] == list(supported_env_ids())


def test_action_spec_matches_description():
    assert action_spec("Reacher-v5") == ActionSpec("continuous", dim=2, low=[-1.0, -1.0], high=[1.0, 1.0])


class TestUnknownEnv:
    @pytest.mark.parametrize("call", [describe_env, action_spec, make_env])
    def test_names_the_id_and_lists_supported(self, call):
        with pytest.raises(UnknownEnvError) as excinfo:
            call("NoSuchEnv-v0")
        message = str(excinfo.value)
        assert "NoSuchEnv-v0" in message and "CartPole-v1" in message
        assert isinstance(excinfo.value, ValueError)

    def test_known_gymnasium_id_outside_the_catalogue_is_rejected(self):
        with pytest.raises(UnknownEnvError):
            describe_env("LunarLander-v3")


class TestMakeEnv:
    def test_max_steps_shortens_the_time_limit(self):
        assert make_env("CartPole-v1", max_steps=20).spec.max_episode_steps == 20

    def test_max_steps_never_lengthens_it(self):
        assert make_env("CartPole-v1", max_steps=5000).spec.max_episode_steps == 500
