"""train_bc: learning, splits, ensembles, goals, masks, checkpoints, config validation."""

import json
import re

import numpy as np
import pytest
import torch

from learning.algos.bc import train_bc
from learning.data.demonstrations import ActionSpec, Demonstrations
from learning.models.registry import build_model
from learning.train import preparation
from learning.train.config import PRESETS, TrainConfig
from learning.train.loop import EpochMetrics, Trainer, TrainState


def make_demos(kind="continuous", *, episodes=10, steps=200, obs_dim=6, act_dim=3, seed=0, noise=0.0):
    """Demonstrations of a fixed random teacher: linear (continuous) or argmax-linear."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(episodes * steps, obs_dim)).astype(np.float32)
    teacher = np.random.default_rng(1000).normal(size=(obs_dim, act_dim)).astype(np.float32)
    ids = np.repeat(np.arange(episodes), steps)
    if kind == "discrete":
        actions = (obs @ teacher).argmax(axis=1).astype(np.int64)
        spec = ActionSpec("discrete", dim=1, num_actions=act_dim)
    else:
        actions = (obs @ teacher + noise * rng.normal(size=(len(obs), act_dim))).astype(np.float32)
        spec = ActionSpec("continuous", dim=act_dim, low=[-10.0] * act_dim, high=[10.0] * act_dim)
    return Demonstrations(observations=obs, actions=actions, episode_ids=ids, action_spec=spec)


def weights(result):
    return [p.detach().clone() for p in result.policy.model.mlp.parameters()]


FAST = dict(hidden_dims=(32, 32), epochs=3, batch_size=64)
KINDS = ["continuous", "discrete"]


class TestLearning:
    def test_learns_a_linear_teacher(self):
        demos = make_demos("continuous", episodes=20)
        result = train_bc(TrainConfig(hidden_dims=(64, 64), epochs=15, batch_size=64), demos)
        test = make_demos("continuous", episodes=2, seed=7)
        pred = result.policy.predict(test.observations).actions
        mse = float(np.mean((pred - test.actions) ** 2))
        # The teacher's actions have variance ~6 per dimension; an MLP gets it to <1%.
        assert mse < 0.05, mse
        assert result.best_val_loss < 0.01

    def test_learns_a_known_classifier(self):
        demos = make_demos("discrete", episodes=20)
        result = train_bc(TrainConfig(hidden_dims=(64, 64), epochs=15, batch_size=64), demos)
        test = make_demos("discrete", episodes=2, seed=7)
        accuracy = float(np.mean(result.policy.predict(test.observations).actions == test.actions))
        assert accuracy > 0.95, accuracy
        assert result.history[-1]["val_accuracy"] > 0.95

    @pytest.mark.parametrize("kind", KINDS)
    @pytest.mark.parametrize("members", [1, 3])
    def test_parameters_change_after_one_step(self, kind, members):
        config = TrainConfig(hidden_dims=(16, 16), max_steps=1, ensemble_size=members)
        result = train_bc(config, make_demos(kind, episodes=3, steps=100))
        assert result.steps == 1
        initial = build_model(result.policy.spec, generator=torch.Generator().manual_seed(config.seed))
        for before, after in zip(
            initial.mlp.parameters(), result.policy.model.mlp.parameters(), strict=True
        ):
            assert not torch.equal(before, after)

    @pytest.mark.parametrize("kind", KINDS)
    def test_same_seed_same_weights(self, kind):
        demos = make_demos(kind, episodes=4, steps=100)
        config = TrainConfig(**FAST, ensemble_size=2, dropout=0.1, noise_injection_std=0.1)
        a, b = train_bc(config, demos), train_bc(config, demos)
        for wa, wb in zip(weights(a), weights(b), strict=True):
            assert torch.equal(wa, wb)
        c = train_bc(TrainConfig(**FAST, ensemble_size=2, seed=1), demos)
        assert not torch.equal(weights(a)[0], weights(c)[0])

    @pytest.mark.parametrize("kind", KINDS)
    def test_metrics_per_epoch(self, kind):
        seen: list[EpochMetrics] = []
        result = train_bc(
            TrainConfig(**FAST), make_demos(kind, episodes=4, steps=100), on_epoch=lambda m, s: seen.append(m)
        )
        assert [m.epoch for m in seen] == [1, 2, 3]
        assert result.history == [m.to_dict() for m in seen]
        has_accuracy = kind == "discrete"
        assert ("train_accuracy" in result.history[0]) == has_accuracy
        assert ("val_accuracy" in result.history[0]) == has_accuracy
        best = [m.best_val_loss for m in seen]
        assert best == sorted(best, reverse=True)
        assert result.best_val_loss == min(m.val_loss for m in seen)
        assert all(m.samples_per_s > 0 and m.train_loss > 0 for m in seen)

    def test_max_steps_overrides_epochs(self):
        result = train_bc(
            TrainConfig(hidden_dims=(8,), batch_size=50, epochs=100, max_steps=13),
            make_demos(episodes=5, steps=100),
        )  # 400 training rows: 8 steps/epoch
        assert result.steps == 13
        assert [h["step"] for h in result.history] == [8, 13]

    def test_observation_only_demos_are_rejected(self):
        demos = make_demos(episodes=2, steps=10)
        demos = Demonstrations(observations=demos.observations, actions=None, episode_ids=demos.episode_ids)
        with pytest.raises(ValueError, match="observation-only"):
            train_bc(TrainConfig(), demos)

    def test_bounded_actions_stay_in_the_box(self):
        demos = make_demos(episodes=4, steps=100)
        spec = ActionSpec("continuous", dim=3, low=[-1.0] * 3, high=[1.0] * 3)
        clipped = Demonstrations(
            observations=demos.observations,
            actions=np.clip(demos.actions, -1, 1),
            episode_ids=demos.episode_ids,
            action_spec=spec,
        )
        result = train_bc(TrainConfig(**{**FAST, "epochs": 30}, bound_actions=True), clipped)
        actions = result.policy.predict(demos.observations * 100).actions
        assert np.abs(actions).max() <= 1.0
        assert result.best_val_loss < 0.5

    @pytest.mark.parametrize("kind", KINDS)
    def test_regularisers_and_augmentation_train(self, kind):
        config = TrainConfig.from_dict(
            {
                **FAST,
                "dropout": 0.2,
                "weight_decay": 1e-3,
                "noise_injection_std": 0.1,
                "action_reg_coef": 0.01,
                "augmentation": {"copies": 2, "noise_std": 0.05},
                "activation": "elu",
            }
        )
        result = train_bc(config, make_demos(kind, episodes=4, steps=100))
        assert any("augmentation" in n for n in result.notes)
        assert np.isfinite(result.best_val_loss)


class TestValidationSplit:
    def test_split_is_by_episode(self):
        demos = make_demos(episodes=10, steps=30)
        train_rows, val_rows, notes = preparation._split(demos, 0.2, seed=0)
        train_eps = set(demos.episode_ids[train_rows])
        val_eps = set(demos.episode_ids[val_rows])
        assert len(val_eps) == 2 and not train_eps & val_eps
        assert len(train_rows) + len(val_rows) == demos.num_transitions
        assert len(val_rows) == 2 * 30  # whole episodes
        assert "2 of 10 episodes" in notes[0]

    def test_at_least_one_validation_episode(self):
        demos = make_demos(episodes=2, steps=30)
        _, val_rows, _ = preparation._split(demos, 0.01, seed=0)
        assert len(set(demos.episode_ids[val_rows])) == 1

    def test_one_episode_falls_back_to_transitions_and_says_so(self):
        result = train_bc(TrainConfig(**FAST), make_demos(episodes=1, steps=300))
        assert any("only one episode" in n for n in result.notes)
        assert result.best_val_loss is not None

    def test_no_validation_keeps_the_last_weights(self):
        result = train_bc(TrainConfig(**FAST, val_split=0.0), make_demos(episodes=3, steps=50))
        assert result.best_val_loss is None and result.best_epoch == 3
        assert any("no validation" in n for n in result.notes)

    def test_early_stopping_keeps_the_best_epoch(self):
        rng = np.random.default_rng(0)
        demos = make_demos("discrete", episodes=10, steps=40)
        noisy = Demonstrations(
            observations=demos.observations,
            actions=rng.integers(0, 3, size=len(demos.actions)),
            episode_ids=demos.episode_ids,
            action_spec=demos.action_spec,
        )
        config = TrainConfig(
            hidden_dims=(128, 128), lr=3e-3, batch_size=32, epochs=60, early_stopping_patience=2
        )
        result = train_bc(config, noisy)  # random labels: validation loss soon rises
        assert len(result.history) < 60
        val = [h["val_loss"] for h in result.history]
        assert result.best_epoch == 1 + int(np.argmin(val))
        assert len(val) == result.best_epoch + 2
        assert any("early stopping" in n for n in result.notes)


class TestEnsemble:
    def test_members_differ_and_are_uncertain_off_data(self):
        demos = make_demos(episodes=5, steps=100)
        result = train_bc(TrainConfig(**FAST, ensemble_size=4), demos)
        for w in weights(result):
            assert not torch.equal(w[0], w[1])
        net = result.policy.model
        with torch.no_grad():
            per_member = net(torch.from_numpy(demos.observations[:10]))  # (E, B, A)
        assert not torch.allclose(per_member[0], per_member[1])
        on_data = result.policy.predict(demos.observations[:100]).std.mean()
        off_data = result.policy.predict(demos.observations[:100] * 8).std.mean()
        assert on_data > 0 and off_data > 2 * on_data

    def test_each_member_draws_its_own_bootstrap_sample(self):
        demos = make_demos(episodes=5, steps=100)
        config = TrainConfig(hidden_dims=(8,), batch_size=50, ensemble_size=3, val_split=0.0)
        generator = torch.Generator().manual_seed(0)
        _, network, data = preparation.prepare(config, demos, (), generator)
        data = preparation.TrainingData(
            train_x=torch.arange(500.0)[:, None],
            train_y=data.train_y,
            val_x=None,
            val_y=None,
            observation_features=1,
            notes=(),
        )
        trainer = Trainer(config, network, data, generator, "")
        rows = torch.cat([b.observations[..., 0] for b in trainer._batches(10)], dim=1).long()  # (E, 500)
        assert rows.shape == (3, 500)
        assert not torch.equal(rows[0], rows[1]) and not torch.equal(rows[1], rows[2])
        for member in rows:
            assert len(member.unique()) < 400  # with replacement: ~63% distinct

    def test_single_member_sees_every_transition_once_per_epoch(self):
        demos = make_demos(episodes=5, steps=100)
        config = TrainConfig(hidden_dims=(8,), batch_size=50, val_split=0.0)
        generator = torch.Generator().manual_seed(0)
        _, network, data = preparation.prepare(config, demos, (), generator)
        data = preparation.TrainingData(
            train_x=torch.arange(500.0)[:, None],
            train_y=data.train_y,
            val_x=None,
            val_y=None,
            observation_features=1,
            notes=(),
        )
        trainer = Trainer(config, network, data, generator, "")
        rows = torch.cat([b.observations[0, :, 0] for b in trainer._batches(10)]).long()
        assert sorted(rows.tolist()) == list(range(500))


class TestCheckpoint:
    @pytest.mark.parametrize("kind", KINDS)
    def test_resume_equals_an_uninterrupted_run(self, kind):
        demos = make_demos(kind, episodes=5, steps=100)
        config = TrainConfig(
            hidden_dims=(16, 16),
            epochs=4,
            batch_size=32,
            ensemble_size=2,
            dropout=0.1,
            noise_injection_std=0.05,
        )
        full = train_bc(config, demos)

        saved = {}

        class Cancelled(Exception):
            pass

        def stop_after_two(metrics: EpochMetrics, state: TrainState) -> None:
            if state.checkpoint_due:
                saved["bytes"] = state.to_bytes()
            if metrics.epoch == 2:
                raise Cancelled

        with pytest.raises(Cancelled):
            train_bc(config, demos, on_epoch=stop_after_two, checkpoint_every=2)
        resumed = train_bc(config, demos, resume=saved["bytes"])
        for a, b in zip(weights(full), weights(resumed), strict=True):
            assert torch.equal(a, b)

        def without_speed(history):
            return [{k: v for k, v in h.items() if k != "samples_per_s"} for h in history]

        assert without_speed(resumed.history) == without_speed(full.history)
        assert resumed.best_val_loss == full.best_val_loss

    def test_checkpoint_is_safetensors_without_pickle(self):
        saved = []
        train_bc(
            TrainConfig(**FAST),
            make_demos(episodes=3, steps=50),
            on_epoch=lambda m, s: saved.append(s.to_bytes()),
        )
        header_len = int.from_bytes(saved[-1][:8], "little")
        header = json.loads(saved[-1][8 : 8 + header_len])
        state = json.loads(header["__metadata__"]["state"])
        assert state["epoch"] == 3 and len(state["history"]) == 3
        assert "model.mlp.weights.0" in header and "adam.exp_avg.mlp.weights.0" in header

    def test_resume_rejects_other_config_or_garbage(self):
        demos = make_demos(episodes=3, steps=50)
        saved = []
        train_bc(TrainConfig(**FAST), demos, on_epoch=lambda m, s: saved.append(s.to_bytes()))
        with pytest.raises(ValueError, match="resume"):
            train_bc(TrainConfig(**{**FAST, "lr": 0.01}), demos, resume=saved[0])
        with pytest.raises(ValueError, match="resume"):
            train_bc(TrainConfig(**FAST), demos, resume=b"not a checkpoint at all")
        with pytest.raises(ValueError, match="resume"):
            train_bc(TrainConfig(**FAST), demos, resume=saved[0][:200])

    def test_callback_exception_propagates(self):
        calls = []

        def cancel(metrics, state):
            calls.append(metrics.epoch)
            raise KeyboardInterrupt

        with pytest.raises(KeyboardInterrupt):
            train_bc(TrainConfig(**FAST), make_demos(episodes=3, steps=50), on_epoch=cancel)
        assert calls == [1]


class TestInputs:
    def test_narrow_data_of_an_lqr_expert(self):
        """A pendulum held within ~1e-3 rad of upright plus a constant feature."""
        rng = np.random.default_rng(0)
        n = 4000
        theta, theta_dot = rng.normal(0, 1e-3, n), rng.normal(0, 2e-3, n)
        obs = np.stack([np.cos(theta), np.sin(theta), theta_dot, np.full(n, 7.0)], 1)
        torque = -(30.0 * theta + 5.0 * theta_dot)  # ~3e-2
        demos = Demonstrations(
            observations=obs.astype(np.float32),
            actions=torque[:, None].astype(np.float32),
            episode_ids=np.repeat(np.arange(20), n // 20),
            action_spec=ActionSpec("continuous", dim=1),
        )
        result = train_bc(TrainConfig(hidden_dims=(64, 64), epochs=15, batch_size=64), demos)
        assert any("constant input features" in n for n in result.notes)
        pred = result.policy.predict(demos.observations).actions[:, 0]
        r2 = 1 - np.mean((pred - torque) ** 2) / np.var(torque)
        assert r2 > 0.95, r2
        moved = demos.observations[:5].copy()
        moved[:, 3] = 7.5  # the constant feature moves at deployment: no blow-up
        assert np.abs(result.policy.predict(moved).actions).max() < 1.0

    def test_goal_conditioning_uses_the_goal(self):
        """Episodes walk from a start to their final position; action = goal - position."""
        rng = np.random.default_rng(0)
        episodes, steps = 40, 20
        obs, actions = [], []
        for _ in range(episodes):
            start, end = rng.uniform(-1, 1, 2), rng.uniform(-1, 1, 2)
            path = start + np.linspace(0, 1, steps)[:, None] * (end - start)
            obs.append(path)
            actions.append(end - path)
        demos = Demonstrations(
            observations=np.concatenate(obs).astype(np.float32),
            actions=np.concatenate(actions).astype(np.float32),
            episode_ids=np.repeat(np.arange(episodes), steps),
            action_spec=ActionSpec("continuous", dim=2),
        )
        result = train_bc(
            TrainConfig(hidden_dims=(64, 64), epochs=30, batch_size=32), demos, goal_dims=(0, 1)
        )
        assert result.policy.goal_conditioned
        positions = rng.uniform(-0.5, 0.5, (50, 2)).astype(np.float32)
        goals = rng.uniform(-0.5, 0.5, (50, 2)).astype(np.float32)
        pred = result.policy.predict(positions, goals).actions
        assert np.mean((pred - (goals - positions)) ** 2) < 0.01
        other = result.policy.predict(positions, -goals).actions
        assert np.mean(np.abs(other - pred)) > 0.2

    @pytest.mark.parametrize("kind", KINDS)
    def test_observation_mask_removes_features(self, kind):
        demos = make_demos(kind, episodes=4, steps=100)
        result = train_bc(TrainConfig(**FAST, observation_mask=(1, 4), ensemble_size=2), demos)
        obs = demos.observations[:20].copy()
        changed = obs.copy()
        changed[:, [1, 4]] = np.random.default_rng(3).normal(size=(20, 2)) * 100
        a, b = result.policy.predict(obs), result.policy.predict(changed)
        np.testing.assert_array_equal(a.actions, b.actions)
        c = obs.copy()
        c[:, 0] += 3
        assert not np.array_equal(result.policy.predict(c).actions, a.actions)

    def test_bad_goal_dims_or_mask(self):
        demos = make_demos(episodes=2, steps=10)
        with pytest.raises(ValueError, match="goal_dims"):
            train_bc(TrainConfig(**FAST), demos, goal_dims=(6,))
        with pytest.raises(ValueError, match="observation_mask"):
            train_bc(TrainConfig(**FAST, observation_mask=(9,)), demos)
        with pytest.raises(ValueError, match="observation_mask"):
            train_bc(TrainConfig(**FAST, observation_mask=tuple(range(6))), demos)


class TestTrainConfig:
    @pytest.mark.parametrize(
        "field,value",
        [
            ("hidden_dims", [0]),
            ("hidden_dims", [64, -1]),
            ("hidden_dims", "64"),
            ("activation", "gelu"),
            ("lr", 0),
            ("lr", -1e-3),
            ("lr", float("nan")),
            ("lr", "1"),
            ("batch_size", 0),
            ("batch_size", 2.5),
            ("batch_size", True),
            ("epochs", 0),
            ("max_steps", 0),
            ("val_split", 1.0),
            ("val_split", -0.1),
            ("dropout", 1.0),
            ("weight_decay", -1.0),
            ("ensemble_size", 0),
            ("ensemble_size", 1000),
            ("augmentation", {"copies": -1}),
            ("augmentation", {"noise_std": -1.0}),
            ("augmentation", {"mystery": 1}),
            ("augmentation", 3),
            ("noise_injection_std", -0.1),
            ("action_reg_coef", -1.0),
            ("normalize_observations", "yes"),
            ("bound_actions", 1),
            ("observation_mask", [-1]),
            ("observation_mask", [2, 2]),
            ("early_stopping_patience", 0),
            ("seed", -1),
            ("seed", 1.5),
        ],
    )
    def test_bad_values_name_the_field(self, field, value):
        with pytest.raises(ValueError, match=field) as info:
            TrainConfig.from_dict({field: value})
        assert "must be" in str(info.value) or "unknown key" in str(info.value)

    def test_allowed_values_are_listed(self):
        with pytest.raises(ValueError, match=re.escape("relu | tanh | elu")):
            TrainConfig(activation="sigmoid")

    def test_early_stopping_needs_validation(self):
        with pytest.raises(ValueError, match="early_stopping_patience"):
            TrainConfig(val_split=0.0, early_stopping_patience=3)

    def test_unknown_key_and_preset(self):
        with pytest.raises(ValueError, match="learning_rate"):
            TrainConfig.from_dict({"learning_rate": 0.1})
        with pytest.raises(ValueError, match="preset"):
            TrainConfig.from_dict({}, preset="turbo")

    def test_presets(self):
        assert PRESETS["conservative"].hidden_dims == (128, 128)
        assert (PRESETS["conservative"].lr, PRESETS["conservative"].batch_size) == (1e-4, 128)
        assert PRESETS["standard"] == TrainConfig()
        aggressive = PRESETS["aggressive"]
        assert (aggressive.hidden_dims, aggressive.lr, aggressive.batch_size) == ((512, 512, 256), 3e-3, 512)

    def test_from_dict_applies_overrides_to_the_preset(self):
        config = TrainConfig.from_dict(
            {"lr": 0.5, "hidden_dims": [7], "augmentation": {"copies": 2}}, preset="aggressive"
        )
        assert config.lr == 0.5 and config.hidden_dims == (7,)
        assert config.batch_size == 512 and config.augmentation.copies == 2

    def test_to_dict_round_trips_through_json(self):
        config = TrainConfig(
            hidden_dims=(3, 4),
            observation_mask=(1,),
            max_steps=10,
            augmentation={"copies": 1, "noise_std": 0.1},
        )
        d = json.loads(json.dumps(config.to_dict()))
        assert d["hidden_dims"] == [3, 4] and d["augmentation"] == {"copies": 1, "noise_std": 0.1}
        assert TrainConfig.from_dict(d) == config
