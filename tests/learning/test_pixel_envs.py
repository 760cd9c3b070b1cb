"""Pixel environments: spaces, frames, determinism, experts on the privileged state, and
collect / evaluate / DAgger with frames (a few short episodes: a frame costs ~1-3 ms)."""

import dataclasses
import os
import signal
import time

import numpy as np
import pytest

from learning.algos import dagger_state
from learning.algos.bc import train_bc
from learning.algos.dagger import ROLLOUT_SEED_OFFSET, DaggerOptions, train_dagger
from learning.data.demonstrations import Demonstrations
from learning.data.errors import DataError
from learning.envs.chunk_execution import ChunkExecutor, Execution
from learning.envs.compatibility import fit_demonstrations
from learning.envs.demonstrators import BimodalReacher, pausing_reacher
from learning.envs.experts import NoisyDemonstrations, get_expert, has_expert
from learning.envs.interactive import aggregate
from learning.envs.observed import Observed
from learning.envs.pixels import PIXEL_TASKS, PRIVILEGED
from learning.envs.registry import describe_env, make_env, supported_env_ids
from learning.envs.rollout import collect, collect_episodes, evaluate
from learning.serving.actor import policy_actor
from learning.train.config import TrainConfig

REACHER = "bcserve/ReacherPixels-v0"
PENDULUM = "bcserve/InvertedPendulumPixels-v0"
SHAPES = {REACHER: ("top", 6, 10), PENDULUM: ("side", 0, 4)}
"""env -> (camera, state dim, privileged dim)."""


@pytest.fixture(scope="module")
def reacher_demos() -> Demonstrations:
    return collect(get_expert(REACHER), REACHER, episodes=3, seed=0, max_steps=20, num_envs=2)


@pytest.mark.parametrize("env_id", [REACHER, PENDULUM])
class TestSpaces:
    def test_supported_and_described_with_cameras(self, env_id):
        cam, state_dim, _ = SHAPES[env_id]
        assert env_id in supported_env_ids()
        d = describe_env(env_id)
        assert d["images"] == {cam: [64, 64, 3]}
        assert d["observation"]["dim"] == state_dim
        assert d["has_expert"] is True and has_expert(env_id)
        assert d["max_episode_steps"] == describe_env(PIXEL_TASKS[env_id].base_id)["max_episode_steps"]

    def test_observation_is_state_and_frames_and_info_has_the_full_observation(self, env_id):
        cam, state_dim, full_dim = SHAPES[env_id]
        env = make_env(env_id)
        try:
            obs, info = env.reset(seed=1)
            assert env.observation_space.contains(obs)
            assert obs["state"].shape == (state_dim,) and obs["state"].dtype == np.float32
            assert obs["images"][cam].shape == (64, 64, 3) and obs["images"][cam].dtype == np.uint8
            full = info[PRIVILEGED]
            assert full.shape == (full_dim,)
            state_part = full[list(PIXEL_TASKS[env_id].state_indices)].astype(np.float32)
            np.testing.assert_array_equal(obs["state"], state_part)
            obs, _, _, _, info = env.step(env.action_space.sample())
            assert env.observation_space.contains(obs) and info[PRIVILEGED].shape == (full_dim,)
        finally:
            env.close()

    def test_same_seed_same_frames_other_seed_other_frames(self, env_id):
        cam = SHAPES[env_id][0]

        def frames(seed: int) -> np.ndarray:
            env = make_env(env_id)
            try:
                obs, _ = env.reset(seed=seed)
                out = [obs["images"][cam]]
                for _ in range(3):
                    obs, *_ = env.step(np.full(env.action_space.shape, 0.5, dtype=np.float32))
                    out.append(obs["images"][cam])
                return np.stack(out)
            finally:
                env.close()

        a = frames(3)
        np.testing.assert_array_equal(a, frames(3))
        assert not np.array_equal(a, frames(4))
        assert not np.array_equal(a[0], a[-1])  # the scene moves


def _reacher_frame_with_target(env, xy: tuple[float, float]) -> np.ndarray:
    """The top frame with the arm where it is and the target moved to ``xy``."""
    base = env.unwrapped
    qpos = base.data.qpos.copy()
    qpos[2:4] = xy
    base.set_state(qpos, base.data.qvel.copy())  # runs mj_forward
    return env.get_wrapper_attr("render_frames")()["top"]


class TestReacherPicture:
    def test_the_target_is_drawn_where_it_is_and_only_it_changes(self):
        env = make_env(REACHER)
        try:
            env.reset(seed=0)
            a = _reacher_frame_with_target(env, (0.12, 0.12))
            b = _reacher_frame_with_target(env, (-0.12, -0.12))
        finally:
            env.close()

        def red(frame: np.ndarray) -> np.ndarray:  # (k, 2) rows, cols of the target's pixels
            f = frame.astype(int)
            return np.argwhere((f[..., 0] > 180) & (f[..., 1] < 90) & (f[..., 2] < 90))

        # x to the right, y up; ~97 px a metre from the centre (the arena's +-0.33 m in 64 px)
        for frame, (x, y) in ((a, (0.12, 0.12)), (b, (-0.12, -0.12))):
            pixels = red(frame)
            assert len(pixels) >= 6  # a clear blob of pure red, not a speck
            row, col = pixels.mean(axis=0)
            assert col == pytest.approx(31.5 + 97 * x, abs=2.0)
            assert row == pytest.approx(31.5 - 97 * y, abs=2.0)
        changed = np.argwhere(np.any(a != b, axis=-1))  # (k, 2) pixels that differ
        near = [np.abs(changed - red(f).mean(axis=0)).max(axis=1) <= 4 for f in (a, b)]
        assert len(changed) and np.all(near[0] | near[1])  # only around the two target spots

    def test_the_whole_arena_is_in_view(self):
        env = make_env(REACHER)
        try:
            frame = env.reset(seed=0)[0]["images"]["top"].astype(int)
        finally:
            env.close()
        wall = (frame[..., 0] > 150) & (frame[..., 1] < 150) & (frame[..., 2] > 80)  # pink walls
        rows = np.flatnonzero(wall.sum(axis=1) > 40)  # rows that a wall crosses from side to side
        cols = np.flatnonzero(wall.sum(axis=0) > 40)
        assert rows.min() < 5 and rows.max() > 58 and cols.min() < 5 and cols.max() > 58
        assert not wall[6:58, 6:58].sum(axis=1).max() > 10  # inside: no wall, the arena


class TestExperts:
    def test_reacher_expert_succeeds_from_the_privileged_state_as_on_reacher(self):
        pixels = evaluate(get_expert(REACHER), REACHER, episodes=4, seed=0, num_envs=4)
        state = evaluate(get_expert("Reacher-v5"), "Reacher-v5", episodes=4, seed=0, num_envs=4)
        assert pixels.success_rate is not None and pixels.success_rate >= 0.75
        assert pixels.returns == state.returns  # same seeds, same physics, same expert

    def test_pendulum_expert_balances(self):
        result = evaluate(get_expert(PENDULUM), PENDULUM, episodes=2, seed=0, max_steps=100, num_envs=2)
        assert result.lengths == [100, 100] and result.success_rate == 1.0

    def test_expert_acts_on_the_privileged_observation(self):
        expert = get_expert(REACHER)
        assert expert.env_id == REACHER
        full = np.random.default_rng(0).uniform(-1, 1, (5, 10)).astype(np.float32)
        seen = Observed(full[:, [0, 1, 2, 3, 6, 7]], np.arange(5), privileged=full)
        np.testing.assert_array_equal(expert.act_observed(seen), get_expert("Reacher-v5").act(full))


class TestCollect:
    def test_frames_align_with_the_rows(self, reacher_demos):
        demos = reacher_demos
        assert demos.observations.shape == (60, 6) and demos.actions.shape == (60, 2)
        assert demos.image_shapes == {"top": (64, 64, 3)}
        assert demos.images["top"].shape == (60, 64, 64, 3) and demos.images["top"].dtype == np.uint8
        env = make_env(REACHER)
        try:
            obs, _ = env.reset(seed=1)  # episode 1 starts at row 20 with seed 0 + 1
        finally:
            env.close()
        np.testing.assert_array_equal(demos.images["top"][20], obs["images"]["top"])
        np.testing.assert_array_equal(demos.observations[20], obs["state"])

    def test_frames_staged_on_disk_are_the_same_and_leave_no_file(self, reacher_demos, tmp_path):
        expert = get_expert(REACHER)
        staged = collect(expert, REACHER, episodes=3, seed=0, max_steps=20, num_envs=2, frames_dir=tmp_path)
        assert not staged.images["top"].flags.writeable and list(tmp_path.iterdir()) == []
        for name in ("observations", "actions", "episode_ids", "rewards", "terminals", "truncations"):
            np.testing.assert_array_equal(getattr(staged, name), getattr(reacher_demos, name))
        np.testing.assert_array_equal(staged.images["top"], reacher_demos.images["top"])

    def test_pendulum_has_no_state(self):
        demos = collect(get_expert(PENDULUM), PENDULUM, episodes=1, seed=0, max_steps=5)
        assert demos.observations.shape == (5, 0) and demos.images["side"].shape == (5, 64, 64, 3)

    def test_pendulum_demonstrations_are_perturbed_and_labelled_with_the_clean_action(self, tmp_path):
        expert = get_expert(PENDULUM)
        assert isinstance(expert, NoisyDemonstrations) and expert.demonstration_noise > 0
        (first, *_) = episodes = collect_episodes(
            expert, PENDULUM, episodes=3, seed=0, max_steps=40, num_envs=2
        )
        assert [len(e.rewards) for e in episodes] == [40, 40, 40]
        full = first.privileged_observations
        assert full is not None and first.privileged_next_observations is not None
        labels = get_expert("InvertedPendulum-v5").act(full)
        np.testing.assert_array_equal(first.actions, labels)  # recorded: the expert's clean action
        env = make_env("InvertedPendulum-v5")
        try:  # executed: not that action (the same reset, the clean action: another next state)
            env.reset(seed=0)
            clean_next, *_ = env.step(labels[0])
        finally:
            env.close()
        assert np.abs(clean_next - first.privileged_next_observations[0]).max() > 1e-4
        clean = collect_episodes(expert.expert, PENDULUM, episodes=1, seed=0, max_steps=40)[0]
        assert first.actions.std() > 10 * clean.actions.std()  # the noise shows recoveries
        again = collect(expert, PENDULUM, episodes=3, seed=0, max_steps=40, num_envs=3, frames_dir=tmp_path)
        np.testing.assert_array_equal(again.actions, np.concatenate([e.actions for e in episodes]))
        np.testing.assert_array_equal(
            again.images["side"], np.concatenate([e.images["side"] for e in episodes])
        )
        evaluated = evaluate(expert, PENDULUM, episodes=1, seed=0, max_steps=40)
        assert evaluated.returns == [float(clean.rewards.sum())]  # evaluations act cleanly

    def test_fits_its_env_and_no_other(self, reacher_demos):
        assert fit_demonstrations(reacher_demos, REACHER).dim == 2
        with pytest.raises(DataError, match="observations: have 6 dims"):
            fit_demonstrations(reacher_demos, "Reacher-v5")
        stateless = dataclasses.replace(reacher_demos, images={})
        with pytest.raises(DataError, match=r"images: .*camera 'top'"):
            fit_demonstrations(stateless, REACHER)
        side = dataclasses.replace(reacher_demos, images={"side": reacher_demos.images["top"]})
        with pytest.raises(DataError, match=r"images_side: .*no camera 'side'"):
            fit_demonstrations(side, REACHER)

    def test_aggregate_keeps_frames(self, reacher_demos):
        both = aggregate(reacher_demos, reacher_demos)
        assert both.images["top"].shape == (120, 64, 64, 3) and both.num_episodes == 6
        np.testing.assert_array_equal(both.images["top"][60:], reacher_demos.images["top"])


class _FrameReader:
    """Acts on frames only: pushes toward the frame's brightest column (records what it saw)."""

    def __init__(self) -> None:
        self.seen: list[tuple[tuple, tuple]] = []

    def act_observed(self, observed: Observed) -> np.ndarray:
        frames = observed.images["side"]  # (n, 64, 64, 3)
        self.seen.append((observed.observations.shape, frames.shape))
        column = frames.astype(np.float32).sum(axis=(1, 3)).argmax(axis=1)  # (n,)
        return ((column - 31.5) / 32.0)[:, None].astype(np.float32)


class TestPoliciesSeeFrames:
    def test_evaluate_passes_every_running_envs_frames(self):
        reader = _FrameReader()
        result = evaluate(reader, PENDULUM, episodes=3, seed=0, max_steps=10, num_envs=2)
        assert len(result.returns) == 3
        assert reader.seen[0] == ((2, 0), (2, 64, 64, 3))
        assert all(state[0] == frames[0] for state, frames in reader.seen)

    def test_chunk_executor_keeps_a_frame_history_padded_with_the_first(self):
        calls = []

        def chunks(observations, history, images, image_history):
            calls.append((images["side"].copy(), image_history["side"].copy()))
            return np.zeros((len(observations), 1, 1), dtype=np.float32)

        executor = ChunkExecutor(chunks, chunk_size=1, history=2, execution=Execution())
        evaluate(executor, PENDULUM, episodes=1, seed=0, max_steps=4, num_envs=1)
        (first, past0), (second, past1), (_, past2) = calls[:3]
        assert past0.shape == (1, 2, 64, 64, 3)
        np.testing.assert_array_equal(past0[0, 0], first[0])  # before the start: the first frame
        np.testing.assert_array_equal(past1[0], np.stack([first[0], first[0]]))
        np.testing.assert_array_equal(past2[0], np.stack([first[0], second[0]]))


def _tiny(family: str = "mlp", **options) -> TrainConfig:
    return TrainConfig(
        policy_type=family,
        hidden_dims=(16,),
        batch_size=16,
        max_steps=3,
        val_split=0.0,
        options=options or None,
    )


class TestCameraPolicies:
    """Policies trained on frames (a few gradient steps: this checks the plumbing, not skill)."""

    def test_single_step_policy_acts_on_the_envs_frames_as_policy_predict_does(self, reacher_demos):
        policy = train_bc(_tiny(), reacher_demos).policy
        assert policy.spec.images == {"top": (64, 64, 3)}
        actor = policy_actor(policy)
        rows = slice(0, 5)
        seen = Observed(
            reacher_demos.observations[rows], np.arange(5), {"top": reacher_demos.images["top"][rows]}
        )
        expected = policy.predict(
            reacher_demos.observations[rows], images={"top": reacher_demos.images["top"][rows]}
        )
        np.testing.assert_allclose(actor.act_observed(seen), expected.actions, rtol=1e-5, atol=1e-6)
        one = evaluate(actor, REACHER, episodes=2, seed=0, max_steps=8, num_envs=1)
        two = evaluate(policy_actor(policy), REACHER, episodes=2, seed=0, max_steps=8, num_envs=2)
        assert one.lengths == [8, 8]
        np.testing.assert_allclose(one.returns, two.returns, rtol=1e-5)

    def test_history_policy_gets_the_frame_history(self):
        demos = collect(get_expert(PENDULUM), PENDULUM, episodes=2, seed=0, max_steps=12)
        policy = train_bc(_tiny("act", history=2, chunk_size=4), demos).policy
        actor = policy_actor(policy, seed=0)
        assert isinstance(actor, ChunkExecutor) and actor.history == 2
        result = evaluate(actor, PENDULUM, episodes=2, seed=0, max_steps=10, num_envs=2)
        assert len(result.lengths) == 2 and actor.policy_calls > 0
        frames, state = demos.images["side"][:2], demos.observations[:2]  # (2, 64, 64, 3), (2, 0)
        past = np.zeros((2, 2, 0), dtype=np.float32)
        chunks = {}
        for name, rows in (("same", [0, 1]), ("other", [8, 9])):
            older = np.stack([demos.images["side"][rows]] * 2, axis=1)  # (2, 2, 64, 64, 3)
            seen = {"images": {"side": frames}, "image_history": {"side": older}}
            chunks[name] = actor.predict_chunks(state, past, **seen)
            expected = policy.predict(state, history=past, **seen)
            np.testing.assert_allclose(chunks[name], expected.action_chunks, rtol=1e-5, atol=1e-6)
        assert not np.allclose(chunks["same"], chunks["other"])  # the past frames reach the model

    def test_a_policy_asks_for_the_camera_and_frame_size_it_was_trained_on(self, reacher_demos):
        actor = policy_actor(train_bc(_tiny(), reacher_demos).policy)
        with pytest.raises(ValueError, match="images: missing camera 'top'"):
            evaluate(actor, PENDULUM, episodes=1, max_steps=2)
        small = dataclasses.replace(reacher_demos, images={"top": reacher_demos.images["top"][:, ::2, ::2]})
        actor = policy_actor(train_bc(_tiny(), small).policy)  # trained on 32 x 32 frames
        with pytest.raises(ValueError, match=r"images.top: the env's frames are \(64, 64, 3\)"):
            evaluate(actor, REACHER, episodes=1, max_steps=2)

    def test_dagger_relabels_from_the_privileged_state_and_keeps_frames(self, reacher_demos):
        checkpoints, figures = [], []
        options = DaggerOptions(iterations=2, episodes_per_iteration=2, beta=0.5)
        train_dagger(
            _tiny(),
            reacher_demos,
            REACHER,
            options,
            on_checkpoint=checkpoints.append,
            on_iteration=figures.append,
        )
        assert [f["transitions"] for f in figures] == [60, 160]  # 2 rollouts of Reacher's 50 steps
        config_fingerprint = dagger_state.fingerprint(
            _tiny(), reacher_demos, REACHER, {**dataclasses.asdict(options), "seed": 0}
        )
        dataset = dagger_state.decode(checkpoints[-1], config_fingerprint).dataset
        assert dataset.images["top"].shape == (160, 64, 64, 3)
        np.testing.assert_array_equal(dataset.images["top"][:60], reacher_demos.images["top"])
        env = make_env(REACHER)
        try:  # the first rollout resets with seed 0 + ROLLOUT_SEED_OFFSET; its first label is the expert's
            obs, info = env.reset(seed=ROLLOUT_SEED_OFFSET)
        finally:
            env.close()
        np.testing.assert_array_equal(dataset.images["top"][60], obs["images"]["top"])
        full = info[PRIVILEGED].astype(np.float32)[None]
        np.testing.assert_array_equal(dataset.actions[60], get_expert("Reacher-v5").act(full)[0])


@pytest.mark.parametrize("make", [BimodalReacher, pausing_reacher])
def test_demonstrators_act_on_the_privileged_state_as_on_reacher(make):
    pixels = evaluate(make(seed=1), REACHER, episodes=3, seed=0, max_steps=20)
    state = evaluate(make(seed=1), "Reacher-v5", episodes=3, seed=0, max_steps=20)
    assert pixels.returns == state.returns


def test_a_child_forked_after_rendering_gets_an_error_instead_of_hanging():
    make_env(REACHER).reset(seed=0)  # this process has rendered
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: report what rendering does, then leave at once
        try:
            make_env(REACHER).reset(seed=0)
            message = b"rendered"
        except RuntimeError as e:
            message = str(e).encode()
        os.write(write, message[:500])
        os._exit(0)
    os.close(write)
    for _ in range(200):  # 20 s at most
        done, _ = os.waitpid(pid, os.WNOHANG)
        if done:
            break
        time.sleep(0.1)
    else:
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        pytest.fail("the forked child hung")
    with os.fdopen(read, "rb") as pipe:
        assert b"forked after its parent rendered" in pipe.read()
