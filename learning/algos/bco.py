"""Behavioural cloning from observation, BCO(alpha) (Torabi, Warnell & Stone, 2018).

The demonstrations have observations but no actions. A random policy explores the env
and records (s, a, s'); an inverse dynamics model (IDM) a = f(s, s' - s) is trained on
them; it labels consecutive demonstration pairs with inferred actions; ``train_bc`` then
clones those. With ``iterations`` > 1 (the alpha variant) the current policy is rolled out to
gather (s, a, s') nearer the demonstrations' states, and IDM, labels and policy are redone.

The IDM is trained by ``train_bc`` itself on [s, s' - s] features: it gets the same
standardised inputs, cross-entropy (discrete) or MSE on standardised targets
(continuous), episode validation split and best-validation weights as a BC policy,
without a second training loop.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from learning.algos.bc import TrainResult, train_bc
from learning.algos.jobs import Algorithm, EpochReporter, JobHooks, Requirements, RunInputs
from learning.checks import bounded, check_bounds
from learning.data.demonstrations import ActionSpec, Demonstrations, consecutive_pairs
from learning.envs.interactive import aggregate, check_demonstrations
from learning.envs.registry import check_env_id
from learning.envs.rollout import collect
from learning.serving.policy import Policy
from learning.train.config import Augmentation, TrainConfig
from learning.train.loop import EpochMetrics, TrainState

IDM_STEPS = 2000
"""Gradient steps of the default inverse-dynamics training (exploration data is small)."""
IDM_VAL_SPLIT = 0.2
"""Fraction of exploration episodes the default IDM training holds out."""
EXPLORATION_SEED_OFFSET = 10_000
"""Exploration episodes reset with seeds from ``seed + EXPLORATION_SEED_OFFSET`` on, so they
do not replay the episodes an evaluation with a small seed measures."""
_NO_PAIRS = (
    "observations: no consecutive pairs to label (every episode has one step and there "
    "are no next_observations)"
)
NUM_ENVS = 8
"""Lock-step envs per exploration rollout (fixed: the random draws depend on the batching)."""


@dataclass(frozen=True)
class BcoOptions:
    """BCO(alpha): exploration, inverse dynamics, relabelling, cloning, ``iterations`` times."""

    exploration_episodes: int = bounded(20, 1, 10_000)
    """Episodes explored per iteration (a random policy first, then the last iteration's)."""
    iterations: int = bounded(1, 1, 50)
    """BCO(alpha) rounds; 1 is plain BCO(0)."""

    def __post_init__(self) -> None:
        check_bounds(self)


@dataclass(frozen=True)
class InverseDynamics:
    """An inverse dynamics model a = f(s, s' - s) and how well it did on held-out data."""

    model: Policy
    """A policy over the 2·obs_dim features [s, s' - s] whose actions are the env's."""
    val_loss: float | None
    """Validation loss of the kept weights (cross-entropy in nats, or MSE on standardised
    actions); None without validation."""
    val_accuracy: float | None
    """Discrete only: fraction of held-out transitions whose action it recovers."""
    transitions: int
    """(s, a, s') transitions it was trained and validated on."""

    def infer(self, observations: np.ndarray, next_observations: np.ndarray) -> np.ndarray:
        """(N, obs_dim) s and s' -> (N,) int64 or (N, act_dim) float32 inferred actions."""
        return self.model.predict(idm_features(observations, next_observations)).actions


def idm_features(observations: np.ndarray, next_observations: np.ndarray) -> np.ndarray:
    """(N, obs_dim) s and s' -> (N, 2·obs_dim) float32 [s, s' - s]."""
    s = np.asarray(observations, dtype=np.float32)
    return np.concatenate([s, np.asarray(next_observations, dtype=np.float32) - s], axis=1)


def inverse_dynamics_config(config: TrainConfig) -> TrainConfig:
    """The IDM's training config derived from the policy's.

    Same network and optimiser settings and seed; one member; the BC regularisers
    (augmentation, noise, dropout, action penalty, observation mask) off, as they target
    compounding errors of a policy, not a one-step model; a fixed step budget with a
    held-out split, because exploration data is a few hundred transitions.
    """
    return replace(
        config,
        ensemble_size=1,
        augmentation=Augmentation(),
        noise_injection_std=0.0,
        action_reg_coef=0.0,
        dropout=0.0,
        observation_mask=(),
        normalize_observations=True,
        max_steps=IDM_STEPS,
        val_split=IDM_VAL_SPLIT,
        early_stopping_patience=None,
    )


def train_inverse_dynamics(
    config: TrainConfig, transitions: Demonstrations, device: Any = "cpu"
) -> InverseDynamics:
    """Fit a = f(s, s' - s) on ``transitions`` (with actions and next_observations) by ``config``,
    on ``device``."""
    if transitions.actions is None or transitions.next_observations is None:
        raise ValueError("transitions: inverse dynamics needs actions and next_observations")
    features = Demonstrations(
        observations=idm_features(transitions.observations, transitions.next_observations),
        actions=transitions.actions,
        episode_ids=transitions.episode_ids,
        action_spec=transitions.action_spec,
    )
    result = train_bc(config, features, device=device)
    best = result.history[result.best_epoch - 1]
    return InverseDynamics(
        model=result.policy,
        val_loss=result.best_val_loss,
        val_accuracy=best.get("val_accuracy"),
        transitions=transitions.num_transitions,
    )


def label_demonstrations(demos: Demonstrations, idm: InverseDynamics, spec: ActionSpec) -> Demonstrations:
    """Observation-only ``demos`` -> demonstrations with IDM-inferred actions of kind ``spec``.

    Episodes left empty (one step, no next observation) disappear; ids are renumbered.
    """
    rows, next_obs = consecutive_pairs(demos)
    if len(rows) == 0:
        raise ValueError(_NO_PAIRS)
    actions = idm.infer(demos.observations[rows], next_obs)
    _, episode_ids = np.unique(demos.episode_ids[rows], return_inverse=True)
    kept_ends = demos.next_observations is not None  # else the rows with end flags were dropped
    return Demonstrations(
        observations=demos.observations[rows],
        actions=actions,
        episode_ids=episode_ids.astype(np.int64),
        rewards=None if demos.rewards is None else demos.rewards[rows],
        terminals=demos.terminals[rows] if kept_ends and demos.terminals is not None else None,
        truncations=demos.truncations[rows] if kept_ends and demos.truncations is not None else None,
        next_observations=np.asarray(next_obs, dtype=np.float32),
        action_spec=spec,
    )


def explore(
    act: Callable[[np.ndarray], np.ndarray], env_id: str, *, episodes: int, seed: int
) -> Demonstrations:
    """(s, a, s') of ``episodes`` episodes of ``act``; episode i resets with seed + i."""
    return collect(act, env_id, episodes=episodes, seed=seed, num_envs=NUM_ENVS)


def random_actions(spec: ActionSpec, rng: np.random.Generator) -> Callable[[np.ndarray], np.ndarray]:
    """A batched uniform random policy over the env's action space, drawing from ``rng``."""

    def act(observations: np.ndarray) -> np.ndarray:
        n = len(observations)
        if spec.type == "discrete":
            assert spec.num_actions is not None
            return rng.integers(spec.num_actions, size=n)  # (n,)
        assert spec.low is not None and spec.high is not None
        return rng.uniform(spec.low, spec.high, size=(n, spec.dim)).astype(np.float32)  # (n, dim)

    return act


def train_bco(
    config: TrainConfig,
    demos: Demonstrations,
    env_id: str,
    options: BcoOptions = BcoOptions(),
    *,
    seed: int = 0,
    on_epoch: Callable[[EpochMetrics, TrainState], None] | None = None,
    resume: bytes | None = None,
    idm_config: TrainConfig | None = None,
    device: Any = "cpu",
) -> TrainResult:
    """BCO(alpha): a BC policy for ``env_id`` from observation-only ``demos``.

    Iteration 0 explores with a uniform random policy; iteration k ≥ 1 rolls out the
    policy of iteration k - 1. Each explores ``options.exploration_episodes`` episodes (resets
    ``seed + EXPLORATION_SEED_OFFSET + k·exploration_episodes + i``), adds them to the
    IDM's data, retrains the IDM from scratch (``idm_config``, default
    ``inverse_dynamics_config(config)``), relabels the demos and retrains the policy.
    ``options.iterations`` = 1 is plain BCO(0). ``on_epoch`` and ``resume`` go to the final
    policy training only (every step before it is deterministic in the seeds, so a resumed
    run relabels the same actions). The IDM's figures are appended to ``notes``. The IDM and
    the policy train on ``device`` (``train_bc``).
    """
    spec = _check_inputs(demos, env_id)
    exploration_episodes, iterations = options.exploration_episodes, options.iterations
    idm_config = idm_config or inverse_dynamics_config(config)
    rng = np.random.default_rng([seed, 0])
    act: Callable[[np.ndarray], np.ndarray] = random_actions(spec, rng)
    explored: Demonstrations | None = None
    for k in range(iterations):
        start = seed + EXPLORATION_SEED_OFFSET + k * exploration_episodes
        batch = explore(act, env_id, episodes=exploration_episodes, seed=start)
        explored = batch if explored is None else aggregate(explored, batch)
        idm = train_inverse_dynamics(idm_config, explored, device)
        labelled = label_demonstrations(demos, idm, spec)
        final = k == iterations - 1
        result = train_bc(
            config, labelled, on_epoch=on_epoch if final else None, resume=resume if final else None,
            device=device,
        )
        act = _policy_act(result.policy)
    return replace(result, notes=(*result.notes, _idm_note(idm, iterations, exploration_episodes)))


def _check_inputs(demos: Demonstrations, env_id: str) -> ActionSpec:
    """The env's action spec, after checking that the call makes sense."""
    check_env_id(env_id)
    if demos.actions is not None or demos.action_spec.type != "none":
        raise ValueError(
            f"actions: BCO takes observation-only demonstrations (action type 'none'), got "
            f"{demos.action_spec.type!r} actions; train those with bc or dagger"
        )
    spec = check_demonstrations(demos, env_id)
    if len(consecutive_pairs(demos)[0]) == 0:
        raise ValueError(_NO_PAIRS)
    return spec


def _policy_act(policy: Policy) -> Callable[[np.ndarray], np.ndarray]:
    return lambda observations: policy.predict(observations).actions


def _idm_note(idm: InverseDynamics, iterations: int, exploration_episodes: int) -> str:
    figures = f"val_loss {idm.val_loss:.4g}" if idm.val_loss is not None else "no validation"
    if idm.val_accuracy is not None:
        figures += f", val_accuracy {idm.val_accuracy:.3f}"
    return (
        f"bco: inverse dynamics model {figures} on held-out exploration episodes; trained on "
        f"{idm.transitions} transitions from {iterations} x {exploration_episodes} episodes"
    )


def run(inputs: RunInputs, hooks: JobHooks) -> TrainResult:
    """A BCO job: the final policy training checkpoints and resumes like BC's."""
    assert inputs.demos is not None and inputs.env_id is not None  # the route checked
    return train_bco(
        inputs.config, inputs.demos, inputs.env_id, inputs.options, seed=inputs.config.seed,
        on_epoch=EpochReporter(hooks), resume=hooks.load_checkpoint(), device=inputs.device,
    )


ALGORITHM = Algorithm(
    name="bco",
    summary="Behavioural cloning from observation: an inverse dynamics model learnt by exploring "
    "env_id labels an observation-only dataset, then BC (BCO(alpha) with iterations > 1).",
    options=BcoOptions,
    requires=Requirements(actions="none", env=True),
    run=run,
)
