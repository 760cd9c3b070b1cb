"""Policy: predict with uncertainty, input validation, safetensors + JSON files."""

import json

import numpy as np
import pytest
import safetensors.torch
import torch

from learning.algos.bc import train_bc
from learning.serving.policy import Policy
from learning.train.config import TrainConfig
from tests.learning.test_bc import make_demos

KINDS = ["continuous", "discrete"]


def trained(kind="continuous", members=3, goal_dims=(), **config):
    demos = make_demos(kind, episodes=4, steps=50)
    config = TrainConfig(
        **{"hidden_dims": (16,), "epochs": 2, "batch_size": 32, "ensemble_size": members, **config}
    )
    return train_bc(config, demos, goal_dims=goal_dims).policy, demos


class TestPredict:
    @pytest.mark.parametrize("members", [1, 3])
    @pytest.mark.parametrize("batch", [1, 17])
    def test_continuous_shapes(self, members, batch):
        policy, demos = trained("continuous", members)
        p = policy.predict(demos.observations[:batch])
        assert p.actions.shape == (batch, 3) and p.actions.dtype == np.float32
        assert p.std.shape == (batch, 3) and p.probabilities is None
        assert (p.std == 0).all() if members == 1 else (p.std > 0).all()

    @pytest.mark.parametrize("members", [1, 3])
    @pytest.mark.parametrize("batch", [1, 17])
    def test_discrete_shapes(self, members, batch):
        policy, demos = trained("discrete", members)
        p = policy.predict(demos.observations[:batch])
        assert p.actions.shape == (batch,) and p.actions.dtype == np.int64
        assert p.probabilities.shape == (batch, 3) and p.std is None
        np.testing.assert_allclose(p.probabilities.sum(1), 1.0, rtol=1e-5)
        np.testing.assert_array_equal(p.actions, p.probabilities.argmax(1))
        assert p.entropy.shape == (batch,) and (p.entropy >= 0).all()
        assert ((p.agreement >= 0) & (p.agreement <= 1)).all()
        if members == 1:
            assert (p.agreement == 1).all()

    def test_ensemble_action_is_the_members_mean(self):
        policy, demos = trained("continuous", 3)
        obs = demos.observations[:5]
        with torch.no_grad():
            members = policy.model(torch.from_numpy(obs)).numpy()  # (E, B, A)
        p = policy.predict(obs)
        np.testing.assert_allclose(p.actions, members.mean(0), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(p.std, members.std(0), rtol=1e-4, atol=1e-6)

    @pytest.mark.parametrize(
        "obs,match",
        [
            (np.zeros((2, 5)), r"expected shape \(batch, 6\)"),
            (np.zeros(6), r"expected shape \(batch, 6\)"),
            (np.array([[np.nan] * 6]), "NaN"),
            (np.array([[np.inf] * 6]), "NaN or Inf"),
            ([["a"] * 6], "numbers"),
        ],
    )
    def test_bad_observations(self, obs, match):
        policy, _ = trained("continuous", 1)
        with pytest.raises(ValueError, match=match):
            policy.predict(obs)

    def test_goals_are_checked(self):
        policy, demos = trained("continuous", 1, goal_dims=(0, 2))
        obs = demos.observations[:4]
        with pytest.raises(ValueError, match="goal-conditioned"):
            policy.predict(obs)
        with pytest.raises(ValueError, match=r"goals: expected shape \(batch, 2\)"):
            policy.predict(obs, np.zeros((4, 3)))
        with pytest.raises(ValueError, match="3 goals for 4 observations"):
            policy.predict(obs, np.zeros((3, 2)))
        assert policy.predict(obs, np.zeros((4, 2))).actions.shape == (4, 3)
        plain, _ = trained("continuous", 1)
        with pytest.raises(ValueError, match="not goal-conditioned"):
            plain.predict(obs, np.zeros((4, 2)))


class TestSmallBatchPath:
    """The numpy forward for a few observations answers as the torch path (``model.predict``)."""

    @pytest.mark.parametrize(
        "kind,members,config",
        [
            ("continuous", 1, {}),
            ("continuous", 3, {"activation": "tanh", "observation_mask": (1,)}),
            ("continuous", 2, {"bound_actions": True, "activation": "elu", "hidden_dims": (16, 8)}),
            ("discrete", 1, {}),
            ("discrete", 3, {"activation": "elu"}),
        ],
    )
    @pytest.mark.parametrize("batch", [1, 3])
    def test_matches_torch(self, kind, members, config, batch):
        policy, demos = trained(kind, members, **config)
        obs = demos.observations[:batch]
        assert policy._small is not None and policy._small.fits(batch)
        fast = policy.predict(obs)
        slow = policy.model.predict(torch.from_numpy(obs))
        for name in ("actions", "std", "probabilities", "entropy", "agreement"):
            a, b = getattr(fast, name), getattr(slow, name)
            assert (a is None) == (b is None), name
            if a is not None:
                assert a.dtype == b.dtype and a.shape == b.shape, name
                np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6, err_msg=name)

    def test_goal_conditioned(self):
        policy, demos = trained("continuous", 2, goal_dims=(0, 1))
        obs, goals = demos.observations[:2], demos.observations[2:4, :2]
        slow = policy.model.predict(torch.from_numpy(obs), torch.from_numpy(goals))
        np.testing.assert_allclose(policy.predict(obs, goals).actions, slow.actions, rtol=1e-5, atol=1e-6)

    def test_large_batches_and_other_families_use_torch(self):
        policy, _ = trained("continuous", 1, hidden_dims=(512, 512))
        assert not policy._small.fits(2)
        act, _ = trained("continuous", 1, policy_type="act")
        assert act._small is None


class TestFiles:
    @pytest.mark.parametrize("kind", KINDS)
    def test_round_trip(self, kind):
        policy, demos = trained(
            kind, 2, goal_dims=(1,), observation_mask=(3,), bound_actions=kind == "continuous"
        )
        weights, config = policy.to_files()
        loaded = Policy.from_files(weights, config)
        obs, goals = demos.observations[:9], demos.observations[:9, [1]]
        a, b = policy.predict(obs, goals), loaded.predict(obs, goals)
        for field in ("actions", "std", "probabilities", "entropy", "agreement"):
            if getattr(a, field) is not None:
                np.testing.assert_array_equal(getattr(a, field), getattr(b, field))

    def test_config_json_describes_the_policy(self):
        policy, _ = trained("discrete", 2, goal_dims=(1,), observation_mask=(3,))
        d = json.loads(policy.to_files()[1])
        assert d["observation_dim"] == 6 and d["ensemble_size"] == 2
        assert d["action"]["type"] == "discrete" and d["action"]["num_actions"] == 3
        assert d["goal_dims"] == [1] and d["observation_mask"] == [3]
        assert d["hidden_dims"] == [16] and d["activation"] == "relu"
        assert d["bound_actions"] is False and d["format_version"] == 3
        assert d["images"] == {} and d["image_encoder"] == "conv"
        assert d["policy_type"] == "mlp" and d["options"] == {}

    def test_weights_are_plain_safetensors(self):
        policy, _ = trained("continuous", 2)
        tensors = safetensors.torch.load(policy.to_files()[0])
        assert tensors["mlp.weights.0"].shape == (2, 6, 16)
        names = {"input_mean", "input_std", "action_mean", "action_std"}
        assert {f"normalizer.{n}" for n in names} <= set(tensors)

    def test_corrupted_or_mismatched_files_raise_value_error(self):
        policy, _ = trained("continuous", 2)
        weights, config = policy.to_files()
        d = json.loads(config)
        cases = [
            (weights[: len(weights) // 2], config),
            (b"garbage", config),
            (weights, "{not json"),
            (weights, json.dumps({**d, "format_version": 99})),
            (weights, json.dumps({**d, "hidden_dims": [32]})),
            (weights, json.dumps({**d, "ensemble_size": 3})),
            (weights, json.dumps({**d, "observation_dim": 7})),
            (weights, json.dumps({**d, "activation": "swish"})),
            (weights, json.dumps({**d, "policy_type": "gmm-xl"})),
            (weights, json.dumps({**d, "options": {"chunk_size": 3}})),
            (weights, json.dumps({k: v for k, v in d.items() if k != "action"})),
            (weights, json.dumps([1, 2])),
        ]
        for w, c in cases:
            with pytest.raises(ValueError):
                Policy.from_files(w, c)
        tensors = safetensors.torch.load(weights)
        tensors["normalizer.input_std"][0] = float("nan")
        with pytest.raises(ValueError, match="NaN"):
            Policy.from_files(safetensors.torch.save(tensors), config)
