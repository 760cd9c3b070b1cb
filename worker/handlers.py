"""Job handlers: what each kind of job does between claim and finish."""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import torch
from sqlalchemy.orm import Session

from app.db.models import Dataset, PolicyVersion
from app.schemas.job_params import CollectJobParams, EvaluateJobParams, TrainJobParams
from app.services.datasets import (
    add_dataset,
    get_dataset,
    load_demonstrations,
    restore_removed,
    store_arrays,
    twin_of,
)
from app.services.policies import (
    add_evaluation,
    add_trained_version,
    load_policy,
    training_dataset,
    version_by_id,
)
from app.services.rewards import load_reward
from learning.algos.jobs import RunInputs
from learning.algos.registry import get_algorithm
from learning.envs import rollout
from learning.envs.experts import get_expert
from learning.runtime import resolve_device
from learning.serving.actor import policy_actor
from worker.runner import JobContext

# --- training --------------------------------------------------------------------------


class JobHooks:
    """``learning.algos.jobs.JobHooks`` on a ``JobContext``: an algorithm's progress, metrics
    and checkpoints go to its job row."""

    def __init__(self, ctx: JobContext) -> None:
        self.ctx = ctx
        self.metrics: dict[str, Any] = dict(ctx.metrics)  # a redelivered job continues its metrics
        self.last_checkpoint = time.monotonic()

    def report(self, fraction: float, *, force: bool = False) -> None:
        self.ctx.report(fraction, self.metrics, force=force)

    def checkpoint_due(self) -> bool:
        return time.monotonic() - self.last_checkpoint >= self.ctx.settings.checkpoint_every_s

    def save_checkpoint(self, data: bytes) -> None:
        self.ctx.save_checkpoint(data)
        self.last_checkpoint = time.monotonic()

    def load_checkpoint(self) -> bytes | None:
        return self.ctx.load_checkpoint()


def train_policy(ctx: JobContext) -> dict[str, Any]:
    """Any registered algorithm (``learning.algos.registry``), from claim to published version."""
    params = TrainJobParams.model_validate(ctx.params)
    device = resolve_device(ctx.settings.device)  # BCSERVE_DEVICE=cuda without one fails the job here
    dataset = demos = reward = None
    if params.dataset_id is not None:  # ``rl`` trains on a stored reward, with no dataset
        dataset = ctx.transaction("load dataset", lambda session: get_dataset(session, params.dataset_id))
        demos = load_demonstrations(ctx.store, dataset)
    if params.reward_version_id is not None:
        reward_version = ctx.transaction(
            "load reward", lambda session: version_by_id(session, params.reward_version_id)
        )
        reward = load_reward(ctx.store, reward_version)
    hooks = JobHooks(ctx)
    inputs = RunInputs(
        config=params.config, options=params.options, demos=demos, env_id=params.env_id,
        goal_dims=() if dataset is None else tuple(dataset.goal_dims), reward=reward, device=device,
    )
    try:
        result = get_algorithm(params.algorithm).run(inputs, hooks)
    finally:
        if device.type == "cuda":  # the job's tensors are gone: hand their cached blocks back
            torch.cuda.empty_cache()  # to the GPU's other processes (other pool processes)
    metrics = {
        **hooks.metrics,
        "best_val_loss": result.best_val_loss,
        "best_epoch": result.best_epoch,  # the kept epoch: the curves mark it
        "notes": result.notes,
    }
    ctx.report(0.99, metrics, force=True)

    def publish(session: Session) -> dict[str, Any]:
        version = add_trained_version(
            session, store=ctx.store, params=params, job_id=ctx.job_id, dataset=dataset,
            policy=result.policy, metrics=metrics, reward=result.reward,
        )
        return {"policy": version.policy_name, "version": version.version}

    return ctx.finish(publish)


# --- evaluation and collection -------------------------------------------------------
# A redelivered evaluation or collection restarts from zero rather than resuming: its
# rollouts are seeded, so the rerun gives the same numbers (and the same arrays, stored under
# the same content hash), and its one row (Evaluation, Dataset) is written only by the
# delivery holding the lease, in the transaction that marks the job succeeded.


def evaluate_policy(ctx: JobContext) -> dict[str, Any]:
    params = EvaluateJobParams.model_validate(ctx.params)

    def read(session: Session) -> tuple[PolicyVersion, Dataset | None]:
        version = version_by_id(session, params.policy_version_id)
        return version, training_dataset(session, version)

    version, dataset = ctx.transaction("load policy", read)
    policy = load_policy(ctx.store, version)
    env_id, episodes, seed, max_steps = params.env_id, params.episodes, params.seed, params.max_steps
    actor = policy_actor(policy, execution=params.execution(), seed=seed)
    used = getattr(actor, "execution", None)  # chunked policies: how their chunks were executed
    result = rollout.evaluate(
        actor,
        env_id,
        episodes=episodes,
        seed=seed,
        max_steps=max_steps,
        on_progress=lambda f: ctx.report(0.85 * f),
    )
    ctx.report(0.9, force=True)
    random = rollout.random_baseline(env_id, episodes=episodes, seed=seed, max_steps=max_steps)
    expert = (dataset.episode_return or {}).get("mean") if dataset else None
    summary = {
        **result.to_dict(),
        "env_id": env_id,
        "episodes": episodes,
        "seed": seed,
        "execution": None if used is None else dataclasses.asdict(used),
        "random_return": random.mean_return,
        "expert_return": expert,
        "normalized_score": None
        if expert is None
        else rollout.normalized_score(result.mean_return, random.mean_return, expert),
        "policy": version.policy_name,
        "version": version.version,
    }

    def store_evaluation(session: Session) -> dict[str, Any]:
        add_evaluation(session, version=version, job_id=ctx.job_id, params=params, result=summary)
        return summary

    return ctx.finish(store_evaluation)


def collect_demos(ctx: JobContext) -> dict[str, Any]:
    params = CollectJobParams.model_validate(ctx.params)
    demos = rollout.collect(
        get_expert(params.env_id),
        params.env_id,
        episodes=params.episodes,
        seed=params.seed,
        max_steps=params.max_steps,
        on_progress=lambda f: ctx.report(0.9 * f),
        frames_dir=ctx.store.tmp_dir,  # a pixel env's frames wait on disk, not in memory
    )
    sha, size = store_arrays(ctx.store, demos)

    def add_collected(session: Session) -> dict[str, Any]:
        dataset = add_dataset(
            session=session,
            demos=demos,
            name=params.name,
            env_id=params.env_id,
            fmt="npz",
            goal_dims=[],
            sha256=sha,
            size_bytes=size,
            arrays_sha256=sha,
            twin=twin_of(session, sha),
        )
        return {"dataset_id": dataset.id, "mean_return": (dataset.episode_return or {}).get("mean")}

    result = ctx.finish(add_collected)
    restore_removed(ctx.store, demos, sha)  # a twin deleted meanwhile took the shared file
    return result
