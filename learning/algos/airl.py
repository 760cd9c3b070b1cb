"""Adversarial inverse RL: ``airl`` (Fu, Luo & Levine, 2018) and ``gail`` (Ho & Ermon, 2016),
with SAC as the off-policy learner (Kostrikov et al., 2019: about 1e5 env steps where
on-policy GAIL needs millions).

A discriminator tells the demonstrations' transitions from the learner's replay buffer; SAC
learns from the reward it implies while exploring ``env_id`` (no expert is asked). The job's
policy is the deterministic actor, an ordinary ``mlp`` version; the discriminator's reward
(``learning.irl.reward``) is stored beside it. An optional BC warm start clones the
demonstrations into the actor's mean before any interaction.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from typing import Any

from learning.algos.bc import TrainResult, train_bc
from learning.algos.jobs import Algorithm, JobHooks, Requirements, RunInputs
from learning.algos.rl import IRL_DEVICE_NOTE, RlOptions, RoundReporter
from learning.checks import bounded
from learning.data.demonstrations import Demonstrations
from learning.envs.interactive import check_demonstrations
from learning.irl.loop import AdversarialLoop, LoopSettings, fingerprint
from learning.irl.reward import RewardKind, RewardSpec
from learning.train.config import TrainConfig


@dataclass(frozen=True)
class AdversarialOptions(RlOptions):
    """Options of ``airl`` and ``gail``: SAC's (those of ``rl``) and the discriminator's."""

    disc_updates: int = bounded(100, 1, 10_000)
    """Discriminator updates per round (each round: ``round_steps`` env steps)."""
    demo_batch: int = bounded(256, 16, 4096)
    """Demonstration transitions (and as many learner ones) per discriminator batch."""
    gradient_penalty: float = bounded(10.0, 0.0, 1000.0)
    """Weight of the gradient penalty (||grad|| - 1)^2 on interpolated transitions."""
    bc_warm_start: bool = False
    """Start the actor's mean from BC on the demonstrations (with the job's config)."""
    reward_normalization: bool = True
    """Divide the learner's rewards by the standard deviation of the replay buffer's rewards."""
    state_only: bool = True
    """AIRL: the reward depends on the state alone, so it transfers (GAIL: always (s, a))."""

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("bc_warm_start", "reward_normalization", "state_only"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}: must be true or false, got {getattr(self, name)!r}")

    def loop_settings(self, config: TrainConfig) -> LoopSettings:
        return replace(
            super().loop_settings(config), disc_updates=self.disc_updates, demo_batch=self.demo_batch,
            gradient_penalty=self.gradient_penalty, disc_lr=self.rl_lr,
            reward_normalization=self.reward_normalization,
        )


def warm_start_config(config: TrainConfig) -> TrainConfig:
    """BC for the warm start: one member, tanh-bounded actions like the actor's, mlp."""
    return replace(config, ensemble_size=1, bound_actions=True, policy_type="mlp")


def train_adversarial(
    kind: RewardKind,
    inputs: RunInputs,
    hooks: JobHooks | None = None,
    on_round: Callable[[AdversarialLoop], None] | None = None,
) -> TrainResult:
    """AIRL or GAIL on ``inputs.demos`` in ``inputs.env_id``; resumes from ``hooks``' checkpoint.
    ``on_round`` sees the loop after every round (the benchmark evaluates the live actor)."""
    demos, env_id, options, config = inputs.demos, inputs.env_id, inputs.options, inputs.config
    assert demos is not None and env_id is not None  # the route checked
    action = check_demonstrations(demos, env_id)
    _check(demos, env_id)
    state_only = options.state_only and kind == "airl"
    settings = options.loop_settings(config)
    spec = RewardSpec(
        kind=kind, observation_dim=demos.observations.shape[1], action=action, state_only=state_only,
        hidden_dims=tuple(config.hidden_dims), gamma=settings.sac.gamma, env_id=env_id,
    )
    loop = AdversarialLoop(env_id, settings, source="discriminator", demos=demos, reward_spec=spec)
    key = fingerprint(kind, asdict(options), config.to_dict(), env_id, demos=demos)
    resume = hooks.load_checkpoint() if hooks is not None else None
    notes: list[str] = []
    if resume is not None:
        loop.restore(resume, key)
        if hooks is not None:
            hooks.metrics.setdefault("resumed_at_env_step", []).append(loop.state.env_steps)
    elif options.bc_warm_start:
        warm = train_bc(warm_start_config(config), demos)
        loop.sac.warm_start(warm.policy)
        notes.append(f"{kind}: actor warm-started by BC ({warm.steps} steps)")
    reporter = None if hooks is None else RoundReporter(hooks, settings.env_steps, key)

    def each_round(run: AdversarialLoop) -> None:
        for callback in (reporter, on_round):
            if callback is not None:
                callback(run)

    loop.run(each_round)
    last = loop.state.history[-1] if loop.state.history else {}
    notes.append(
        f"{kind}: {loop.state.env_steps} env steps, {loop.state.episodes} episodes; last round: "
        f"discriminator accuracy {last.get('disc_accuracy')}, training return {last.get('true_return')}"
    )
    notes.append(IRL_DEVICE_NOTE)
    policy = loop.sac.to_policy(extra={"train_config": config.to_dict(), "algorithm": kind})
    return TrainResult(
        policy=policy, history=loop.state.history, best_val_loss=None, best_epoch=0,
        steps=loop.state.env_steps, notes=tuple(notes), reward=loop.learned_reward(spec),
    )


def _check(demos: Demonstrations, env_id: str) -> None:
    if demos.actions is None or demos.action_spec.type != "continuous":
        raise ValueError(f"actions: adversarial IRL needs continuous actions ({env_id})")
    if demos.images:
        raise ValueError("images: inverse RL takes state observations only, not cameras")


def _run(kind: RewardKind) -> Any:
    return lambda inputs, hooks: train_adversarial(kind, inputs, hooks)


_NEEDS = Requirements(env=True, continuous_actions=True)
AIRL = Algorithm(
    name="airl",
    summary="Adversarial inverse RL: a reward (state-only by default, so it transfers) learnt "
    "from the demonstrations while SAC explores env_id; the reward is kept with the version.",
    options=AdversarialOptions,
    requires=_NEEDS,
    run=_run("airl"),
)
GAIL = Algorithm(
    name="gail",
    summary="Generative adversarial imitation with SAC in env_id: a discriminator's logit over "
    "(state, action) as the reward; kept with the version.",
    options=AdversarialOptions,
    requires=_NEEDS,
    run=_run("gail"),
)
