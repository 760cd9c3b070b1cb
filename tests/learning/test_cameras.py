"""Camera observations through the policy core: every family learns from frames, resumes
bit for bit, serves frames, and refuses the wrong ones by name."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from learning.algos.bc import train_bc
from learning.algos.jobs import EpochReporter
from learning.data.demonstrations import ActionSpec, Demonstrations
from learning.models.vision import random_shift
from learning.serving.policy import Policy
from learning.train.config import CAMERA_MAX_STEPS, TrainConfig
from learning.train.loop import Trainer
from learning.train.preparation import prepare

SIDE = 24
FAMILIES = {
    "mlp": {},
    "gmm": {},
    "act": {"chunk_size": 2},
    "diffusion": {"horizon": 2, "sampling_steps": 4, "num_samples": 1},
}


def dot_demos(n_episodes=24, steps=10, state_dim=2, seed=0, channels=3) -> Demonstrations:
    """A bright square at a random place; the action is its (row, col) in [-1, 1]. The state is
    noise: only the frame tells where the square is."""
    rng = np.random.default_rng(seed)
    t = n_episodes * steps
    pos = rng.integers(2, SIDE - 4, size=(t, 2))
    frames = np.full((t, SIDE, SIDE, channels), 30, dtype=np.uint8)
    for i, (r, c) in enumerate(pos):
        frames[i, r : r + 3, c : c + 3] = 250
    actions = (pos / (SIDE - 4) * 2 - 1).astype(np.float32)
    return Demonstrations(
        observations=rng.normal(size=(t, state_dim)).astype(np.float32),
        actions=actions,
        episode_ids=np.repeat(np.arange(n_episodes), steps),
        action_spec=ActionSpec("continuous", dim=2, low=[-1.0, -1.0], high=[1.0, 1.0]),
        images={"top": frames},
    )


def config(policy_type="mlp", **kw) -> TrainConfig:
    base = dict(hidden_dims=(64,), batch_size=32, max_steps=300, lr=3e-3, val_split=0.2, seed=0)
    return TrainConfig.from_dict({**base, "policy_type": policy_type, **FAMILIES[policy_type], **kw})


def action_error(policy: Policy, demos: Demonstrations, history: bool = False) -> float:
    frames = demos.images["top"]
    past = {"top": np.repeat(frames[:, None], policy.model.history, axis=1)} if history else None
    obs = demos.observations
    hist = np.repeat(obs[:, None], policy.model.history, axis=1) if history else None
    out = policy.predict(obs, history=hist, images={"top": frames}, image_history=past, seed=0)
    return float(np.mean((out.actions - demos.actions) ** 2))


class TestLearnsFromFrames:
    @pytest.mark.parametrize("policy_type", sorted(FAMILIES))
    def test_each_family_reads_the_position_from_the_frame(self, policy_type):
        demos, unseen = dot_demos(), dot_demos(seed=1)
        result = train_bc(config(policy_type), demos)
        policy = result.policy
        assert policy.spec.images == {"top": (SIDE, SIDE, 3)}
        baseline = float(np.mean((unseen.actions - demos.actions.mean(axis=0)) ** 2))
        error = action_error(policy, unseen, history=policy.model.history > 0)
        assert error < 0.35 * baseline, (policy_type, error, baseline)

    def test_no_state_at_all(self):
        demos = dot_demos(state_dim=0, channels=1)
        policy = train_bc(config(), demos).policy
        assert policy.spec.observation_dim == 0
        out = policy.predict(None, images={"top": demos.images["top"][:5]})
        assert out.actions.shape == (5, 2)

    def test_without_image_history_the_current_frame_is_repeated(self):
        demos = dot_demos(n_episodes=4, state_dim=0)
        policy = train_bc(config("act", history=1, max_steps=3), demos).policy
        frames = demos.images["top"][:5]
        repeated = policy.predict(None, images={"top": frames}, image_history={"top": frames[:, None]})
        np.testing.assert_array_equal(policy.predict(None, images={"top": frames}).actions, repeated.actions)
        older = policy.predict(None, images={"top": frames}, image_history={"top": frames[::-1, None]})
        assert not np.array_equal(older.actions, repeated.actions)  # the history is read

    def test_the_encoder_learns(self):
        """The conv weights move: gradients reach the encoder through the mlp's kernel."""
        demos = dot_demos(n_episodes=4)
        before = train_bc(config(max_steps=1, lr=1e-12), demos).policy.model.cameras
        after = train_bc(config(max_steps=20), demos).policy.model.cameras
        w0 = before.encoders["top"].trunk[0].weight
        w1 = after.encoders["top"].trunk[0].weight
        assert not torch.allclose(w0, w1)


class TestCameraTrainingLength:
    def test_a_length_the_request_sets_replaces_the_camera_cap(self):
        assert TrainConfig.from_dict({}).camera_max_steps == CAMERA_MAX_STEPS
        steps = {
            json.dumps(d): (
                TrainConfig.from_dict(d).total_steps(30, True),
                TrainConfig.from_dict(d).total_steps(30, False),
            )
            for d in (
                {},
                {"policy_type": "gmm"},
                {"epochs": 300},
                {"max_steps": 5000},
                {"camera_max_steps": None},
                {"epochs": 300, "camera_max_steps": 10},
            )
        }
        assert CAMERA_MAX_STEPS < 100 * 30
        assert list(steps.values()) == [
            (CAMERA_MAX_STEPS, 3000),
            (CAMERA_MAX_STEPS, 6000),
            (9000, 9000),
            (5000, 5000),
            (3000, 3000),
            (10, 9000),
        ]

    def test_camera_data_stops_at_the_cap_and_says_so_state_data_trains_its_epochs(self):
        demos = dot_demos(n_episodes=4)  # 40 rows: 5 batches of 8 an epoch
        cfg = TrainConfig.from_dict(
            {"hidden_dims": [8], "batch_size": 8, "val_split": 0, "camera_max_steps": 7}
        )
        capped = train_bc(cfg, demos)
        assert capped.steps == 7 and len(capped.history) == 2
        assert "camera data (camera_max_steps 7)" in capped.notes[-1]
        # the job's progress counts steps of the capped length, not epochs of 100
        assert [(row["step"], row["total_steps"]) for row in capped.history] == [(5, 7), (7, 7)]
        assert progress_of(cfg, demos) == pytest.approx([0.98 * 5 / 7, 0.98])
        state_only = train_bc(cfg, dataclasses.replace(demos, images={}))
        assert state_only.steps == 100 * 5 and "all 100 epochs" in state_only.notes[-1]


def progress_of(config, demos):
    """The progress a job reports after each epoch of training on ``demos`` (``EpochReporter``)."""

    class Hooks:  # the job's side of JobHooks that the reporter uses
        metrics: dict = {}
        reported: list = []

        def report(self, fraction, force=False):
            self.reported.append(fraction)

        def checkpoint_due(self):
            return False

    hooks = Hooks()
    train_bc(config, demos, on_epoch=EpochReporter(hooks))
    return hooks.reported


class TestResume:
    @pytest.mark.parametrize("policy_type", ["mlp", "act"])
    def test_resume_is_bit_identical(self, policy_type):
        demos = dot_demos(n_episodes=6)
        cfg = config(policy_type, max_steps=None, epochs=4, batch_size=16)
        full = train_bc(cfg, demos)
        states = []
        train_bc(cfg, demos, on_epoch=lambda m, s: states.append(s.to_bytes()) if m.epoch == 2 else None)
        resumed = train_bc(cfg, demos, resume=states[0])
        a, b = full.policy.model.state_dict(), resumed.policy.model.state_dict()
        assert all(torch.equal(a[k], b[k]) for k in a)


class TestServing:
    def test_files_round_trip(self):
        demos = dot_demos(n_episodes=4)
        policy = train_bc(config(max_steps=5, image_encoder="resnet18"), demos).policy
        weights, config_json = policy.to_files()
        assert json.loads(config_json)["images"] == {"top": [SIDE, SIDE, 3]}
        loaded = Policy.from_files(weights, config_json)
        frames = {"top": demos.images["top"][:3]}
        np.testing.assert_array_equal(
            policy.predict(demos.observations[:3], images=frames).actions,
            loaded.predict(demos.observations[:3], images=frames).actions,
        )

    @pytest.mark.parametrize(
        ("images", "message"),
        [
            (None, "images: missing camera 'top'"),
            ({"side": np.zeros((2, SIDE, SIDE, 3), np.uint8)}, "images: missing camera 'top'"),
            (
                {"top": np.zeros((2, SIDE, SIDE, 3), np.uint8), "side": np.zeros((2, 4, 4, 3), np.uint8)},
                "images: unknown camera 'side'",
            ),
            ({"top": np.zeros((2, 8, 8, 3), np.uint8)}, r"images.top: expected shape \(2, 24, 24, 3\)"),
            ({"top": np.zeros((3, SIDE, SIDE, 3), np.uint8)}, r"images.top: expected shape \(2,"),
            ({"top": np.full((2, SIDE, SIDE, 3), 300)}, "images.top: frames must be uint8"),
        ],
    )
    def test_wrong_frames_are_refused_by_name(self, images, message):
        demos = dot_demos(n_episodes=4)
        policy = train_bc(config(max_steps=2), demos).policy
        with pytest.raises(ValueError, match=message):
            policy.predict(demos.observations[:2], images=images)

    def test_a_state_policy_refuses_frames(self):
        demos = dot_demos(n_episodes=4)
        state_only = Demonstrations(
            demos.observations, demos.actions, demos.episode_ids, action_spec=demos.action_spec
        )
        policy = train_bc(config(max_steps=2), state_only).policy
        with pytest.raises(ValueError, match="images: this policy takes no camera frames"):
            policy.predict(demos.observations[:2], images={"top": demos.images["top"][:2]})


def test_random_shift_moves_frames_within_the_pad():
    frames = torch.zeros(64, 9, 9, 1, dtype=torch.uint8)
    frames[:, 4, 4] = 255
    shifted = random_shift(frames, 2, torch.Generator().manual_seed(0))
    assert shifted.dtype == torch.uint8 and shifted.shape == frames.shape
    where = [tuple(np.argwhere(f[..., 0].numpy() == 255)[0]) for f in shifted]
    assert all(2 <= r <= 6 and 2 <= c <= 6 for r, c in where)
    assert len(set(where)) > 10  # offsets vary per frame
    assert torch.equal(random_shift(frames, 0, torch.Generator()), frames)


def test_random_shift_gives_a_group_one_offset():
    frames = torch.zeros(64, 9, 9, 1, dtype=torch.uint8)
    frames[:, 4, 4] = 255
    shifted = random_shift(frames, 2, torch.Generator().manual_seed(0), group=2)
    where = [tuple(np.argwhere(f[..., 0].numpy() == 255)[0]) for f in shifted]
    assert where[0::2] == where[1::2]  # each pair moved alike
    assert len(set(where)) > 10


def test_the_frames_of_a_history_window_are_shifted_alike():
    """A velocity is the motion between a window's frames: one crop offset for the whole window
    (independent offsets of up to 4 pixels drowned a pendulum's 0.3-pixel motion)."""
    demos = dot_demos(n_episodes=4, state_dim=0)
    cfg = config("act", history=1)
    generator = torch.Generator().manual_seed(0)
    _, model, data = prepare(cfg, demos, (), generator)
    trainer = Trainer(cfg, model, data, generator, "")
    rows = torch.arange(8).repeat_interleave(2).view(1, 8, 2)  # each window: one frame twice
    frames = trainer._images(rows, shift=True)["top"]  # (1, 8, 2, H, W, C)
    assert torch.equal(frames[:, :, 0], frames[:, :, 1])
    assert not torch.equal(frames[0, :, 0], demos_frames(demos, 8))  # shifted


def demos_frames(demos: Demonstrations, n: int) -> torch.Tensor:
    return torch.from_numpy(demos.images["top"][:n])


def test_resnet18_trunk_has_torchvisions_shape():
    """11,176,512 parameters: torchvision's resnet18 (11,689,512) less its 512x1000 classifier,
    GroupNorm having BatchNorm's weight and bias per channel; stride 32 to 512 channels."""
    from learning.models.vision import TRUNKS

    trunk, channels, stride = TRUNKS["resnet18"](3)
    assert sum(p.numel() for p in trunk.parameters()) == 11_689_512 - 513_000
    assert trunk(torch.zeros(1, 3, 96, 96)).shape == (1, channels, 96 // stride, 96 // stride)
