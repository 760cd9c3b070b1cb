"""Inverse RL's core: SAC's actor as a served policy, the learned reward's files, absorbing
states, checkpoints that resume, and AIRL/GAIL/rl learning in real MuJoCo envs."""

import math
from dataclasses import replace

import numpy as np
import onnxruntime as ort
import pytest
import torch

from learning.algos.airl import AdversarialOptions, train_adversarial, warm_start_config
from learning.algos.bc import train_bc
from learning.algos.jobs import RunInputs
from learning.algos.rl import RlOptions, train_rl
from learning.envs.experts import get_expert
from learning.envs.registry import action_spec
from learning.envs.rollout import collect, evaluate, random_baseline
from learning.irl.loop import AdversarialLoop, LoopSettings, fingerprint
from learning.irl.reward import LearnedReward, RewardSpec
from learning.irl.sac import Sac, SacSettings, squashed_log_prob
from learning.serving.export import to_onnx
from learning.train.config import TrainConfig

PENDULUM = "Pendulum-v1"
INVERTED = "InvertedPendulum-v5"
SMALL = SacSettings(hidden_dims=(32, 32), batch_size=32)


@pytest.fixture(scope="module")
def pendulum_demos():
    return collect(get_expert(PENDULUM), PENDULUM, episodes=2, seed=0)


def tiny_loop(env_id, demos, *, source="discriminator", steps=400, kind="airl", **changes):
    settings = LoopSettings(
        env_steps=steps, random_steps=100, round_steps=100, disc_updates=3, demo_batch=32, sac=SMALL,
        **changes,
    )
    spec = RewardSpec(
        kind=kind, observation_dim=demos.observations.shape[1], action=action_spec(env_id),
        state_only=kind == "airl", hidden_dims=(32, 32),
    )
    return AdversarialLoop(env_id, settings, source=source, demos=demos, reward_spec=spec), spec


class TestSac:
    def test_the_actors_mean_is_the_served_policy(self):
        sac = Sac(3, action_spec(PENDULUM), SMALL, generator=torch.Generator().manual_seed(0))
        obs = np.random.default_rng(0).normal(size=(16, 3)).astype(np.float32)
        served = sac.to_policy().predict(obs).actions
        np.testing.assert_allclose(served, sac.to_env(sac.act(obs, None, explore=False)), atol=1e-5)
        assert np.abs(served).max() <= 2.0

    def test_squashed_log_prob_is_the_tanh_gaussians(self):
        mean, log_std = 0.5 * torch.randn(64, 2), torch.randn(64, 2).clamp(-2, 0)
        u = (mean + log_std.exp() * torch.randn(64, 2)).clamp(-3, 3)  # tanh(u) stays representable
        dist = torch.distributions.TransformedDistribution(
            torch.distributions.Normal(mean, log_std.exp()), torch.distributions.TanhTransform()
        )
        expected = dist.log_prob(torch.tanh(u)).sum(-1)
        np.testing.assert_allclose(squashed_log_prob(u, mean, log_std), expected, rtol=1e-3, atol=1e-3)

    def test_bc_warm_start_hands_the_policy_to_the_actor(self, pendulum_demos):
        config = warm_start_config(TrainConfig(hidden_dims=(32, 32), max_steps=50))
        bc = train_bc(config, pendulum_demos).policy
        sac = Sac(3, action_spec(PENDULUM), SMALL)
        sac.warm_start(bc)
        obs = pendulum_demos.observations[:20]
        np.testing.assert_allclose(sac.to_policy().predict(obs).actions, bc.predict(obs).actions, atol=1e-5)


class TestLearnedReward:
    SPEC = RewardSpec(kind="gail", observation_dim=3, action=action_spec(PENDULUM), state_only=False,
                      hidden_dims=(16,))

    def test_files_round_trip(self):
        reward = LearnedReward(self.SPEC)
        weights, config = reward.to_files()
        again = LearnedReward.from_files(weights, config)
        obs, act = np.ones((4, 3)), np.zeros((4, 1))
        np.testing.assert_array_equal(again.score(obs, act)["rewards"], reward.score(obs, act)["rewards"])
        assert again.spec == self.SPEC

    @pytest.mark.parametrize("damage", ["truncate", "flip", "json"])
    def test_damaged_files_are_refused(self, damage):
        weights, config = LearnedReward(self.SPEC).to_files()
        if damage == "truncate":
            weights = weights[: len(weights) // 2]
        elif damage == "flip":
            config = config.replace('"gail"', '"ppo"')
        else:
            config = config[:-3]
        with pytest.raises(ValueError, match="reward"):
            LearnedReward.from_files(weights, config)

    @pytest.mark.parametrize(
        ("rows", "fragment"),
        [
            ({"observations": np.ones((2, 3))}, "actions"),
            ({"observations": np.ones((2, 4)), "actions": np.ones((2, 1))}, "observations"),
            ({"observations": np.ones((2, 3)), "actions": np.ones((3, 1))}, "actions"),
            ({"observations": [[1, 2, math.nan]] * 2, "actions": np.ones((2, 1))}, "observations"),
        ],
    )
    def test_bad_rows_name_the_field(self, rows, fragment):
        with pytest.raises(ValueError, match=fragment):
            LearnedReward(self.SPEC).score(**rows)

    def test_state_only_airl_needs_no_actions_and_gives_shaped_rewards(self):
        spec = replace(self.SPEC, kind="airl", state_only=True)
        out = LearnedReward(spec).score(np.ones((5, 3)), next_observations=np.zeros((5, 3)))
        assert out["rewards"].shape == (5,) and out["shaped"].shape == (5,)
        assert not np.allclose(out["rewards"], out["shaped"])


class TestLoop:
    def test_terminations_continue_in_an_absorbing_state(self):
        demos = collect(get_expert(INVERTED), INVERTED, episodes=1, seed=0, max_steps=50)
        loop, _ = tiny_loop(INVERTED, demos, steps=200)  # random steps: episodes end fast
        loop.settings = replace(loop.settings, random_steps=200)
        loop.run()
        b = {k: v[: loop.buffer.size] for k, v in loop.buffer.arrays.items()}
        ended = int(b["next_absorbing"][~b["absorbing"]].sum())
        assert ended >= 5 and b["absorbing"].sum() == ended  # one absorbing self-loop per termination
        assert not b["done"].any()  # nothing stops bootstrapping: the absorbing state has a value
        assert (b["observations"][b["absorbing"]] == 0).all()

        env_loop, _ = tiny_loop(INVERTED, demos, source="env", steps=200)
        env_loop.settings = replace(env_loop.settings, random_steps=200)
        env_loop.run()
        e = {k: v[: env_loop.buffer.size] for k, v in env_loop.buffer.arrays.items()}
        assert e["done"].sum() >= 5 and not e["absorbing"].any()  # the true reward: plain terminals

    def test_checkpoint_resumes_where_it_stopped(self, pendulum_demos):
        loop, _ = tiny_loop(PENDULUM, pendulum_demos)
        key = fingerprint("test", demos=pendulum_demos)
        saved: dict = {}

        def on_round(run):
            if run.state.rounds == 2:
                saved["bytes"] = run.to_bytes(key)
                saved["tensors"] = {k: v.clone() for k, v in run.sac.state_tensors().items()}
                saved["disc"] = {k: v.clone() for k, v in run.net.state_dict().items()}

        loop.run(on_round)
        fresh, _ = tiny_loop(PENDULUM, pendulum_demos)
        fresh.restore(saved["bytes"], key)
        assert fresh.state.env_steps == 200 and fresh.state.rounds == 2 and fresh.buffer.size == 200
        for name, tensor in fresh.sac.state_tensors().items():
            torch.testing.assert_close(tensor, saved["tensors"][name], rtol=0, atol=0, msg=name)
        for name, tensor in fresh.net.state_dict().items():
            torch.testing.assert_close(tensor, saved["disc"][name], rtol=0, atol=0, msg=name)
        fresh.run()
        assert fresh.state.env_steps == 400 and len(fresh.state.history) == 4
        assert fresh.state.history[:2] == loop.state.history[:2]
        with pytest.raises(ValueError, match="another"):
            tiny_loop(PENDULUM, pendulum_demos)[0].restore(saved["bytes"], "other")


QUICK = AdversarialOptions(env_steps=12000, round_steps=1000, rl_batch_size=128)
QUICK_CONFIG = TrainConfig(hidden_dims=(64, 64), seed=0)
"""Small networks and 12k env steps: AIRL went from 0.13 to 0.89 normalised between 8k and 10k
steps on Pendulum so."""


@pytest.fixture(scope="module")
def pendulum_airl(pendulum_demos):
    """AIRL on Pendulum-v1 from 2 demonstrations (BC on them scores about 0.2)."""
    inputs = RunInputs(config=QUICK_CONFIG, options=QUICK, demos=pendulum_demos, env_id=PENDULUM)
    return train_adversarial("airl", inputs)


def normalised(policy, demos, env_id=PENDULUM):
    result = evaluate(lambda o: policy.predict(o).actions, env_id, episodes=10, seed=1000)
    random = random_baseline(env_id, episodes=10, seed=1000).mean_return
    expert = float(np.mean([demos.rewards[s].sum() for s in demos.episode_slices()]))
    return (result.mean_return - random) / (expert - random), result


class TestLearning:
    def test_airl_swings_the_pendulum_up_from_two_demonstrations(self, pendulum_airl, pendulum_demos):
        score, result = normalised(pendulum_airl.policy, pendulum_demos)
        bc = train_bc(TrainConfig(hidden_dims=(64, 64)), pendulum_demos).policy
        bc_score, _ = normalised(bc, pendulum_demos)
        print(f"Pendulum from 2 demonstrations: airl {score:.3f} normalised (success "
              f"{result.success_rate}), bc {bc_score:.3f}")
        # the demonstrations' own return (-62) is far above the expert's mean on other starts, so
        # the normalised score is a hard mark; swinging up in every episode is the task
        assert result.success_rate >= 0.9 and score >= 0.6 and score > bc_score + 0.3
        assert pendulum_airl.reward is not None and pendulum_airl.reward.spec.state_only
        curves = pendulum_airl.history
        assert [row["env_steps"] for row in curves] == list(range(1000, 12001, 1000))
        assert all(0 <= row["disc_accuracy"] <= 1 for row in curves[1:])  # none in the random round
        assert all(row["learned_return"] is not None for row in curves)

    def test_the_policy_exports_to_onnx_like_any_version(self, pendulum_airl, pendulum_demos):
        session = ort.InferenceSession(to_onnx(pendulum_airl.policy), providers=["CPUExecutionProvider"])
        obs = pendulum_demos.observations[:7]
        actions = session.run(["actions"], {"observations": obs})[0]
        np.testing.assert_allclose(actions, pendulum_airl.policy.predict(obs).actions, atol=1e-5)

    def test_rl_on_the_learned_reward_alone(self, pendulum_airl, pendulum_demos):
        # from scratch, rl needs the steps AIRL took: 12k gave 0.88 and 0.89 normalised on the
        # rewards of AIRL seeds 0 and 1, 8k 0.39 and 0.41 (the swing-up not yet learnt)
        options = RlOptions(env_steps=12000, round_steps=2000, rl_batch_size=128)
        inputs = RunInputs(config=QUICK_CONFIG, options=options, env_id=PENDULUM, reward=pendulum_airl.reward)
        result = train_rl(inputs)
        score, _ = normalised(result.policy, pendulum_demos)
        print(f"rl on the AIRL reward alone, Pendulum: {score:.3f} normalised")
        assert score >= 0.6
        assert all(row["disc_accuracy"] is None for row in result.history)

    def test_rl_refuses_a_reward_of_another_shape(self, pendulum_airl):
        with pytest.raises(ValueError, match="observation"):
            train_rl(RunInputs(config=QUICK_CONFIG, options=RlOptions(), env_id=INVERTED,
                               reward=pendulum_airl.reward))

    def test_gail_rejects_discrete_actions(self):
        with pytest.raises(ValueError, match="continuous"):
            tiny_loop("CartPole-v1", collect(get_expert("CartPole-v1"), "CartPole-v1", episodes=1, seed=0),
                      kind="gail")
