"""DAgger: dataset aggregation with a built-in expert (Ross, Gordon & Bagnell, 2011).

Iteration 0 clones the demonstrations. Iteration i ≥ 1 rolls out a mixture of the
expert and the policy of iteration i - 1: at every step, for every env independently,
the expert acts with probability beta**i, else the learner. Every visited state is
labelled with the expert's action, the episodes are appended to the dataset, and a
policy is trained on the whole aggregate. In a pixel env the learner sees the state and
frames, while the expert acts on, and labels from, the privileged full observation; the
rollouts' frames are aggregated with them.

Each iteration trains from scratch rather than warm-starting: that is the algorithm
Ross et al. analyse (the best policy on all data so far, follow-the-leader), the
normalisation statistics are recomputed on the grown dataset instead of going stale, and
``train_bc`` stays the one training loop (it has no warm-start input). On the small
datasets DAgger is used with, retraining costs little next to the rollouts it replaces.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

from learning.algos import dagger_state
from learning.algos.bc import TrainResult, train_bc
from learning.algos.dagger_state import DaggerState
from learning.algos.jobs import Algorithm, EpochReporter, JobHooks, Requirements, RunInputs
from learning.checks import bounded, check_bounds
from learning.data.demonstrations import ActionSpec, Demonstrations
from learning.envs.experts import Expert, get_expert, has_expert
from learning.envs.interactive import aggregate, check_demonstrations
from learning.envs.observed import Observed
from learning.envs.registry import action_spec, check_env_id
from learning.envs.rollout import collect_episodes, demonstrations, episode_policy
from learning.serving.actor import policy_actor
from learning.serving.policy import Policy
from learning.train.config import TrainConfig
from learning.train.loop import EpochMetrics, TrainState

ROLLOUT_SEED_OFFSET = 10_000
"""Rollout episodes reset with seeds from ``seed + ROLLOUT_SEED_OFFSET`` on, so DAgger does
not train on the episodes an evaluation with a small seed measures."""
NUM_ENVS = 8
"""Lock-step envs per rollout (fixed: the expert-or-learner draws depend on the batching)."""



@dataclass(frozen=True)
class DaggerOptions:
    """DAgger: train, roll the expert/learner mixture out, relabel by the expert, aggregate."""

    iterations: int = bounded(5, 1, 50)
    """Training rounds, iteration 0 (plain BC on the demonstrations) included; 1 is plain BC."""
    episodes_per_iteration: int = bounded(10, 1, 1000)
    """Episodes rolled out in each iteration after the first."""
    beta: float = bounded(0.5, 0.0, 1.0)
    """The expert acts with probability beta**i in iteration i."""

    def __post_init__(self) -> None:
        check_bounds(self)


def train_dagger(
    config: TrainConfig,
    demos: Demonstrations,
    env_id: str,
    options: DaggerOptions = DaggerOptions(),
    *,
    seed: int = 0,
    on_epoch: Callable[[EpochMetrics, TrainState], None] | None = None,
    on_iteration: Callable[[dict[str, Any]], None] | None = None,
    on_checkpoint: Callable[[bytes], None] | None = None,
    resume: bytes | None = None,
    device: Any = "cpu",
) -> TrainResult:
    """Train a policy for ``env_id`` by DAgger, starting from ``demos`` (which have actions).

    ``options.iterations`` counts every training round, iteration 0 (plain BC on ``demos``)
    included, so 1 is plain BC. Iteration i ≥ 1 runs ``options.episodes_per_iteration``
    episodes, resetting with seeds ``seed + ROLLOUT_SEED_OFFSET + (i - 1)·episodes_per_iteration + j``.
    ``on_epoch`` is forwarded to every iteration's ``train_bc`` (epochs restart at 1 each
    iteration). ``on_iteration`` gets, after each iteration's training, a dict with
    ``iteration``, ``beta`` (the expert's share, beta**i), ``transitions`` and ``episodes``
    of the dataset trained on, ``rollout_episodes``, ``mean_return`` of the rollouts and
    ``expert_step_fraction`` (None for iteration 0, which has no rollouts) and
    ``best_val_loss``. Returns the last iteration's result.

    ``on_checkpoint`` gets, after each iteration (after ``on_iteration``), bytes that
    ``resume`` takes to continue the same run after that iteration: the aggregated dataset,
    the iteration's policy and the figures so far (``learning.algos.dagger_state``). A resumed
    run draws the same rollouts as an uninterrupted one: every iteration's seeds are fixed.
    Every iteration trains on ``device`` (``train_bc``); the rollouts act on the CPU.
    """
    spec = _check_inputs(demos, env_id)
    iterations, episodes_per_iteration, beta = (
        options.iterations, options.episodes_per_iteration, options.beta
    )
    expert = get_expert(env_id)
    fingerprint = dagger_state.fingerprint(config, demos, env_id, {**asdict(options), "seed": seed})

    def checkpoint(i: int) -> None:
        if on_checkpoint is not None:
            on_checkpoint(dagger_state.encode(DaggerState(i, dataset, result, returns), fingerprint))

    returns: list[float] = []
    if resume is not None:
        state = dagger_state.decode(resume, fingerprint)
        dataset, result, returns, first = state.dataset, state.result, state.returns, state.iteration + 1
    else:
        dataset = replace(demos, action_spec=spec)
        result = train_bc(config, dataset, on_epoch=on_epoch, device=device)
        _report(on_iteration, _figures(0, 1.0, dataset, None, None, result))
        checkpoint(0)
        first = 1
    for i in range(first, iterations):
        mixture = MixturePolicy(expert, result.policy, beta**i, np.random.default_rng([seed, i]))
        start = seed + ROLLOUT_SEED_OFFSET + (i - 1) * episodes_per_iteration
        episodes = collect_episodes(
            mixture, env_id, episodes=episodes_per_iteration, seed=start, num_envs=NUM_ENVS
        )
        rollouts = demonstrations(episodes, action_spec(env_id))
        full = np.concatenate([e.full_observations for e in episodes])  # (T, P) what the expert reads
        dataset = aggregate(dataset, relabel(rollouts, expert, full))
        result = train_bc(config, dataset, on_epoch=on_epoch, device=device)
        episode_returns = rollouts.episode_returns()
        assert episode_returns is not None  # collect records rewards
        returns.append(float(episode_returns.mean()))
        _report(on_iteration, _figures(i, beta**i, dataset, rollouts, mixture.expert_fraction, result))
        checkpoint(i)
    note = (
        f"dagger: {iterations} iterations, dataset grew from {demos.num_transitions} to "
        f"{dataset.num_transitions} transitions; rollout mean returns "
        f"{[round(r, 1) for r in returns]}"
    )
    return replace(result, notes=(*result.notes, note))


class MixturePolicy:
    """Batched per-step mixture: each row gets the expert's action with probability ``p_expert``.

    The learner acts through ``policy_actor``, so a chunked or history-conditioned family
    executes its chunks and keeps its per-episode history as in an evaluation; it is asked
    on every row (its episode state advances) and the expert's rows are then overwritten.
    The expert acts on the env's full observation (``Observed.full``).
    """

    def __init__(self, expert: Expert, learner: Policy, p_expert: float, rng: np.random.Generator) -> None:
        self.expert, self.learner, self.p_expert, self.rng = expert, learner, p_expert, rng
        self._learner_act = episode_policy(policy_actor(learner, seed=0))
        self.steps = 0
        self.expert_steps = 0

    def act_episodes(self, observations: np.ndarray, episode_ids: np.ndarray) -> np.ndarray:
        """A state env's step: the observations are the full observations."""
        return self.act_observed(Observed(observations, episode_ids))

    def act_observed(self, observed: Observed) -> np.ndarray:
        observations = observed.observations
        use_expert = self.rng.random(len(observations)) < self.p_expert  # (B,) bool
        actions = np.array(self._learner_act(observed))  # (B,) or (B, act_dim), a copy
        if use_expert.any():
            actions[use_expert] = self.expert.act(observed.full[use_expert])
        self.steps += len(observations)
        self.expert_steps += int(use_expert.sum())
        return actions

    @property
    def expert_fraction(self) -> float:
        """Share of the steps so far on which the expert acted."""
        return self.expert_steps / self.steps if self.steps else 0.0


def relabel(
    rollouts: Demonstrations, expert: Expert, full_observations: np.ndarray | None = None
) -> Demonstrations:
    """The rollouts with every visited state's action replaced by the expert's, acting on
    ``full_observations`` (T, P) (a pixel env's privileged ones; None: the observations)."""
    seen = rollouts.observations if full_observations is None else full_observations
    return replace(rollouts, actions=expert.act(seen))


def _check_inputs(demos: Demonstrations, env_id: str) -> ActionSpec:
    """The env's action spec, after checking that the call makes sense."""
    check_env_id(env_id)
    if not has_expert(env_id):
        raise ValueError(f"env_id: {env_id!r} has no built-in expert, which DAgger needs")
    if demos.actions is None or demos.action_spec.type == "none":
        raise ValueError("actions: DAgger starts from demonstrations with actions (use bco without)")
    return check_demonstrations(demos, env_id)


def _figures(
    iteration: int,
    p_expert: float,
    dataset: Demonstrations,
    rollouts: Demonstrations | None,
    expert_fraction: float | None,
    result: TrainResult,
) -> dict[str, Any]:
    returns = None if rollouts is None else rollouts.episode_returns()
    return {
        "iteration": iteration,
        "beta": p_expert,
        "transitions": dataset.num_transitions,
        "episodes": dataset.num_episodes,
        "rollout_episodes": 0 if rollouts is None else rollouts.num_episodes,
        "mean_return": None if returns is None else float(returns.mean()),
        "expert_step_fraction": expert_fraction,
        "best_val_loss": result.best_val_loss,
    }


def _report(on_iteration: Callable[[dict[str, Any]], None] | None, figures: dict[str, Any]) -> None:
    if on_iteration is not None:
        on_iteration(figures)


def run(inputs: RunInputs, hooks: JobHooks) -> TrainResult:
    """A DAgger job, checkpointed after every iteration (not within one: each retrains from
    scratch) and resumed after the last finished one."""
    assert inputs.demos is not None and inputs.env_id is not None  # the route checked
    options: DaggerOptions = inputs.options
    reporter = EpochReporter(hooks)
    reporter.rounds, reporter.checkpointing = options.iterations, False
    resume = hooks.load_checkpoint()
    if resume is not None:
        reporter.round = dagger_state.resume_point(resume) + 1
        hooks.metrics.setdefault("resumed_at_iteration", []).append(reporter.round)

    def on_iteration(figures: dict[str, Any]) -> None:
        done = [f for f in hooks.metrics.get("dagger", []) if f["iteration"] < figures["iteration"]]
        hooks.metrics["dagger"] = [*done, figures]  # a rerun iteration replaces its old figures
        reporter.round = figures["iteration"] + 1

    def on_checkpoint(data: bytes) -> None:
        # Metrics are stored before the checkpoint, so they never lag behind what a resume replays.
        hooks.report(0.98 * reporter.round / reporter.rounds, force=True)
        hooks.save_checkpoint(data)

    return train_dagger(
        inputs.config, inputs.demos, inputs.env_id, options, seed=inputs.config.seed,
        on_epoch=reporter, on_iteration=on_iteration, on_checkpoint=on_checkpoint, resume=resume,
        device=inputs.device,
    )


ALGORITHM = Algorithm(
    name="dagger",
    summary="DAgger: BC, then rounds of rollouts in env_id relabelled by its built-in expert and "
    "aggregated (needs an env with an expert).",
    options=DaggerOptions,
    requires=Requirements(env=True, expert=True),
    run=run,
    job_kind="dagger",
)
