"""The gmm, act and diffusion families end to end in the core: train through the one loop,
round-trip the artifact, predict (chunks, history, seed, uncertainty), roll out."""

import numpy as np
import pytest

from learning.algos.bc import train_bc
from learning.data.demonstrations import ActionSpec, Demonstrations
from learning.envs.chunk_execution import ChunkExecutor, Execution
from learning.envs.experts import get_expert
from learning.envs.rollout import collect, evaluate
from learning.serving.actor import ModeTracker, policy_actor
from learning.serving.policy import Policy
from learning.train.config import TrainConfig

FAMILIES = {
    "gmm": {"num_modes": 3},
    "act": {"chunk_size": 4, "history": 2, "d_model": 16, "feedforward_dim": 32, "num_heads": 2},
    "diffusion": {"horizon": 4, "history": 1, "sampling_steps": 4, "diffusion_steps": 20},
}


@pytest.fixture(scope="module")
def pendulum_demos():
    return collect(get_expert("Pendulum-v1"), "Pendulum-v1", episodes=4, seed=0, max_steps=40)


def train(policy_type, demos, **extra):
    config = TrainConfig.from_dict(
        {
            "policy_type": policy_type,
            **FAMILIES[policy_type],
            "hidden_dims": [32, 32],
            "max_steps": 40,
            **extra,
        }
    )
    return train_bc(config, demos)


@pytest.mark.parametrize("policy_type", list(FAMILIES))
def test_trains_round_trips_and_predicts(policy_type, pendulum_demos):
    result = train(policy_type, pendulum_demos)
    history = [h["train_loss"] for h in result.history]
    assert history[-1] < history[0]  # it learnt something through the one loop
    policy = Policy.from_files(*result.policy.to_files())
    assert policy.spec.policy_type == policy_type
    assert policy.spec.options == result.policy.spec.options != {}
    obs = pendulum_demos.observations[:5]
    past = np.repeat(obs[:, None], policy.model.history, axis=1) if policy.model.history else None
    a, b = result.policy.predict(obs, history=past, seed=7), policy.predict(obs, history=past, seed=7)
    np.testing.assert_allclose(a.actions, b.actions, rtol=1e-6)
    assert a.actions.shape == (5, 1) and np.isfinite(a.actions).all()
    assert a.std is not None and a.std.shape == (5, 1)
    if policy_type == "gmm":
        assert a.mode_weights.shape == (5, 3)
        np.testing.assert_allclose(a.mode_weights.sum(axis=1), 1.0, rtol=1e-5)
    else:
        assert a.action_chunks.shape == (5, 4, 1)
        np.testing.assert_array_equal(a.action_chunks[:, 0], a.actions)


def test_history_of_the_wrong_length_is_refused(pendulum_demos):
    policy = train("act", pendulum_demos, max_steps=2).policy
    obs = pendulum_demos.observations[:3]
    with pytest.raises(ValueError, match="history"):
        policy.predict(obs, history=np.zeros((3, 1, obs.shape[1]), dtype=np.float32))


def test_gmm_ensembles_pool_their_members(pendulum_demos):
    policy = train("gmm", pendulum_demos, ensemble_size=3, max_steps=5).policy
    out = policy.predict(pendulum_demos.observations[:2])
    assert out.mode_weights.shape == (2, 9)


def test_diffusion_answers_the_same_for_the_same_seed(pendulum_demos):
    policy = train("diffusion", pendulum_demos, max_steps=5).policy
    obs = pendulum_demos.observations[:3]
    past = obs[:, None]
    same = [policy.predict(obs, history=past, seed=1).action_chunks for _ in range(2)]
    other = policy.predict(obs, history=past, seed=2).action_chunks
    np.testing.assert_array_equal(same[0], same[1])
    assert not np.array_equal(same[0], other)


@pytest.mark.slow
@pytest.mark.parametrize("policy_type", list(FAMILIES))
def test_rollouts_execute_chunks_with_the_stored_default_or_the_evaluations_choice(
    policy_type, pendulum_demos
):
    policy = train(policy_type, pendulum_demos).policy
    actor = policy_actor(policy, seed=0)
    if policy_type == "gmm":
        assert not isinstance(actor, ChunkExecutor)
    else:
        assert isinstance(actor, ChunkExecutor)
        assert actor.execution.execute_steps == policy.spec.options["execute_steps"]
    first = evaluate(actor, "Pendulum-v1", episodes=2, seed=0, max_steps=30)
    again = evaluate(policy_actor(policy, seed=0), "Pendulum-v1", episodes=2, seed=0, max_steps=30)
    assert first.returns == again.returns and np.isfinite(first.returns).all()
    if policy_type != "gmm":
        receding = policy_actor(policy, execution=Execution(execute_steps=4), seed=0)
        evaluate(receding, "Pendulum-v1", episodes=1, seed=0, max_steps=12)
        assert receding.policy_calls == 3  # one chunk of 4 per 4 steps
        with pytest.raises(ValueError, match="execute_steps"):
            policy_actor(policy, execution=Execution(execute_steps=5))


@pytest.mark.parametrize("policy_type", ["gmm", "act"])
def test_onnx_export_matches_predict(policy_type, pendulum_demos):
    import onnxruntime as ort

    from learning.serving.export import to_onnx

    policy = train(policy_type, pendulum_demos, max_steps=5).policy
    sess = ort.InferenceSession(to_onnx(policy), providers=["CPUExecutionProvider"])
    inputs = [i.name for i in sess.get_inputs()]
    assert inputs == (["observations", "history"] if policy_type == "act" else ["observations"])
    obs = pendulum_demos.observations[:7]
    feeds = {"observations": obs}
    past = None
    if policy_type == "act":
        past = pendulum_demos.observations[1:8][:, None].repeat(2, axis=1)  # (7, 2, 3)
        feeds["history"] = past
    want = policy.predict(obs, history=past)
    for name, value in zip([o.name for o in sess.get_outputs()], sess.run(None, feeds), strict=True):
        np.testing.assert_allclose(value, getattr(want, name), atol=1e-5, err_msg=name)


def test_diffusion_has_no_onnx_export(pendulum_demos):
    from learning.serving.export import to_onnx

    with pytest.raises(ValueError, match="safetensors only"):
        to_onnx(train("diffusion", pendulum_demos, max_steps=2).policy)


def test_gmm_rollouts_stay_with_their_mode_until_its_weight_collapses():
    """Demonstrations act +1 with probability sigmoid(4x) and -1 otherwise: re-choosing the
    most likely component flips at x = 0, a tracked episode keeps -1 while that component's
    weight lasts (0.23 at x = 0.3) and leaves it once it collapses (0.02 at x = 1)."""
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, size=(4000, 1)).astype(np.float32)
    actions = np.where(rng.random((4000, 1)) < 1 / (1 + np.exp(-4 * x)), 1.0, -1.0).astype(np.float32)
    demos = Demonstrations(
        observations=x,
        actions=actions,
        episode_ids=np.arange(4000) // 40,
        action_spec=ActionSpec("continuous", 1, None, [-2.0], [2.0]),
    )
    config = TrainConfig.from_dict(  # nll_beta 1 fits this toy with one component at the mean
        {
            "policy_type": "gmm",
            "num_modes": 2,
            "nll_beta": 0.5,
            "hidden_dims": [32, 32],
            "max_steps": 400,
            "lr": 3e-3,
        }
    )
    policy = train_bc(config, demos).policy
    actor = policy_actor(policy)
    assert isinstance(actor, ModeTracker)
    path = np.linspace(-0.6, 1.0, 17, dtype=np.float32)  # episode 0 walks from -0.6 to 1
    tracked = [float(actor.act_episodes(np.array([[v]]), np.array([0]))[0, 0]) for v in path]
    plain = policy.predict(path[:, None]).actions[:, 0]
    at = {round(float(v), 1): k for k, v in enumerate(path)}
    assert tracked[at[-0.6]] < -0.5 and plain[at[0.3]] > 0.5  # the most likely mode flips...
    assert tracked[at[0.3]] < -0.5  # ...the tracked episode keeps its mode
    assert tracked[at[1.0]] > 0.5  # and leaves it once its weight has collapsed
    fresh = actor.act_episodes(np.array([[0.3], [0.3]], dtype=np.float32), np.array([0, 1]))
    assert fresh[0, 0] > 0.5 and fresh[1, 0] > 0.5  # 0 keeps its +1; new episode 1 starts most likely
