"""``rl``: a fresh policy trained by SAC in ``env_id`` on a stored learned reward alone; its
options and round reporting are also those of ``airl`` and ``gail`` (``learning.algos.airl``).

No dataset and no env reward: the reward is a version's AIRL/GAIL reward
(``learning.irl.reward``), its g scored on every replay batch. It is the standard test of a
learned reward, and how a user retrains after the environment's dynamics change.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

from learning.algos.bc import TrainResult
from learning.algos.jobs import Algorithm, JobHooks, Requirements, RunInputs
from learning.checks import bounded, check_bounds
from learning.envs.registry import action_spec, describe_env
from learning.irl.loop import AdversarialLoop, LoopSettings, fingerprint
from learning.irl.sac import SacSettings
from learning.train.config import TrainConfig


@dataclass(frozen=True)
class RlOptions:
    """Options of ``rl``: the interaction budget and SAC's settings."""

    env_steps: int = bounded(30_000, 1_000, 2_000_000)
    """Env steps the learner takes (the job's progress counts them)."""
    learner: Literal["sac"] = "sac"
    """The off-policy RL learner."""
    random_steps: int = bounded(1_000, 0, 100_000)
    """Uniform random steps before the learner acts (they also fill the replay buffer)."""
    round_steps: int = bounded(1_000, 100, 100_000)
    """Env steps per round: a row of curves, a possible checkpoint (and discriminator updates)."""
    rl_lr: float = bounded(3e-4, 1e-6, 1e-1)
    """Learning rate of the actor, critics and temperature (and discriminator)."""
    rl_batch_size: int = bounded(256, 16, 4096)
    """SAC's replay batch."""

    def __post_init__(self) -> None:
        check_bounds(self)
        if self.learner != "sac":
            raise ValueError(f"learner: must be sac, got {self.learner!r}")

    def loop_settings(self, config: TrainConfig) -> LoopSettings:
        return LoopSettings(
            env_steps=self.env_steps, random_steps=self.random_steps, round_steps=self.round_steps,
            seed=config.seed,
            sac=SacSettings(
                hidden_dims=tuple(config.hidden_dims), lr=self.rl_lr, batch_size=self.rl_batch_size
            ),
        )


class RoundReporter:
    """A round's figures into the job: ``metrics["irl"]`` rows, progress in env steps, and a
    checkpoint when one is due."""

    def __init__(self, hooks: JobHooks, total_steps: int, key: str) -> None:
        self.hooks, self.total_steps, self.key = hooks, total_steps, key

    def __call__(self, loop: AdversarialLoop) -> None:
        metrics, state = self.hooks.metrics, loop.state
        metrics["irl"] = list(state.history)
        metrics["env_steps"] = state.env_steps
        checkpoint = self.hooks.checkpoint_due()
        self.hooks.report(0.98 * state.env_steps / self.total_steps, force=checkpoint)
        if checkpoint:
            self.hooks.save_checkpoint(loop.to_bytes(self.key))


def train_rl(inputs: RunInputs, hooks: JobHooks | None = None) -> TrainResult:
    """SAC on ``inputs.reward`` in ``inputs.env_id``; resumes from ``hooks``' checkpoint."""
    reward, env_id, options, config = inputs.reward, inputs.env_id, inputs.options, inputs.config
    assert reward is not None and env_id is not None  # the route checked
    check_reward_fits(reward.spec.observation_dim, reward.spec.action.dim, env_id)
    settings = options.loop_settings(config)
    loop = AdversarialLoop(env_id, settings, source="learned", reward=reward)
    key = fingerprint("rl", asdict(options), config.to_dict(), env_id, reward.to_files()[1])
    resume = hooks.load_checkpoint() if hooks is not None else None
    if resume is not None:
        loop.restore(resume, key)
        if hooks is not None:
            hooks.metrics.setdefault("resumed_at_env_step", []).append(loop.state.env_steps)
    loop.run(None if hooks is None else RoundReporter(hooks, settings.env_steps, key))
    notes = (f"rl: {loop.state.env_steps} env steps on the learned {reward.spec.kind} reward of "
             f"{reward.spec.env_id or 'its env'}", IRL_DEVICE_NOTE)
    policy = loop.sac.to_policy(extra={"train_config": config.to_dict(), "algorithm": "rl"})
    return TrainResult(
        policy=policy, history=loop.state.history, best_val_loss=None, best_epoch=0,
        steps=loop.state.env_steps, notes=notes,
    )


IRL_DEVICE_NOTE = "trained on cpu (the SAC loop of airl, gail and rl has no device path)"
"""What the IRL loops' notes say of ``BCSERVE_DEVICE``: they step an env per action, on the CPU."""


def check_reward_fits(observation_dim: int, action_dim: int, env_id: str) -> None:
    """ValueError unless the reward's observation and action sizes are ``env_id``'s."""
    env_obs = describe_env(env_id)["observation"]["dim"]
    spec = action_spec(env_id)
    if spec.type != "continuous":
        raise ValueError(f"env_id: rl needs continuous actions; {env_id} has {spec.type}")
    if env_obs != observation_dim or spec.dim != action_dim:
        raise ValueError(
            f"env_id: the reward takes {observation_dim} observation values and {action_dim} action "
            f"values; {env_id} has {env_obs} and {spec.dim}"
        )


ALGORITHM = Algorithm(
    name="rl",
    summary="RL (SAC) in env_id on a stored learned reward alone (reward: {policy, version}); no "
    "dataset: retrain after the dynamics change, or test a reward.",
    options=RlOptions,
    requires=Requirements(dataset=False, env=True, reward=True, continuous_actions=True),
    run=lambda inputs, hooks: train_rl(inputs, hooks),
)
