"""Job handlers: what each kind of job does between claim and finish."""

from __future__ import annotations

import dataclasses
import time
from typing import Any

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
from learning.algos import dagger_state
from learning.algos.bc import TrainResult, train_bc
from learning.algos.bco import train_bco
from learning.algos.dagger import train_dagger
from learning.algos.options import BcoOptions, DaggerOptions
from learning.data.demonstrations import Demonstrations
from learning.envs import rollout
from learning.envs.experts import get_expert
from learning.serving.actor import policy_actor
from learning.train.config import TrainConfig
from worker.runner import JobContext

# --- training --------------------------------------------------------------------------


class EpochReporter:
    """Turns per-epoch numbers into job metrics, progress and periodic checkpoints."""

    def __init__(self, ctx: JobContext, planned: int, by_steps: bool) -> None:
        self.ctx, self.planned, self.by_steps = ctx, planned, by_steps
        self.last_checkpoint = time.monotonic()
        self.metrics: dict[str, Any] = {}
        self.round, self.rounds = 0, 1  # DAgger iterations: each trains all epochs again
        self.checkpointing = True
        self.first_epoch: int | None = None

    def __call__(self, epoch_metrics: Any, state: Any) -> None:
        row = dataclasses.asdict(epoch_metrics)
        if self.first_epoch is None:
            self.first_epoch = row["epoch"]
            if self.first_epoch > 1 and self.rounds == 1:  # continued from a checkpoint
                self.metrics.setdefault("resumed_at_epoch", []).append(self.first_epoch)
        for key, value in row.items():
            if key in ("epoch", "step", "best_val_loss", "best_epoch", "samples_per_s") or value is None:
                continue
            series = self.metrics.setdefault(key, [])
            del series[row["epoch"] - 1 :]  # after a resume, replace the replayed epochs
            series.append(value)
        self.metrics.update(
            epoch=row["epoch"],
            step=row.get("step"),
            best_val_loss=row.get("best_val_loss"),
            best_epoch=row.get("best_epoch"),
            samples_per_s=row.get("samples_per_s"),
        )
        done = row.get("step", 0) if self.by_steps else row["epoch"]
        fraction = (self.round + min(done / max(self.planned, 1), 1.0)) / self.rounds
        now = time.monotonic()
        checkpoint = self.checkpointing and now - self.last_checkpoint >= self.ctx.settings.checkpoint_every_s
        # Metrics are stored before the checkpoint, so they never lag behind what a resume replays.
        self.ctx.report(0.98 * fraction, self.metrics, force=checkpoint)
        if checkpoint:
            self.ctx.save_checkpoint(state.to_bytes())
            self.last_checkpoint = now


def _fit(
    ctx: JobContext, params: TrainJobParams, demos: Demonstrations, goal_dims: tuple[int, ...],
    reporter: EpochReporter,
) -> TrainResult:
    """Run the job's algorithm, resuming from the job's checkpoint if it has one (BC and BCO
    at the last checkpointed epoch, DAgger after its last finished iteration)."""
    config, options, env_id = params.config, params.options, params.env_id or ""
    if isinstance(options, BcoOptions):  # the route requires an env_id for bco and dagger
        return train_bco(
            config, demos, env_id, options, seed=config.seed, on_epoch=reporter, resume=ctx.load_checkpoint()
        )
    if isinstance(options, DaggerOptions):
        return _dagger(ctx, config, demos, env_id, options, reporter)
    return train_bc(config, demos, goal_dims=goal_dims, on_epoch=reporter, resume=ctx.load_checkpoint())


def _dagger(
    ctx: JobContext, config: TrainConfig, demos: Demonstrations, env_id: str, options: DaggerOptions,
    reporter: EpochReporter,
) -> TrainResult:
    """DAgger, checkpointed after every iteration (not within one: each retrains from scratch)."""
    reporter.rounds, reporter.checkpointing = options.iterations, False
    resume = ctx.load_checkpoint()
    if resume is not None:
        reporter.round = dagger_state.resume_point(resume) + 1
        reporter.metrics.setdefault("resumed_at_iteration", []).append(reporter.round)

    def on_iteration(figures: dict[str, Any]) -> None:
        done = [f for f in reporter.metrics.get("dagger", []) if f["iteration"] < figures["iteration"]]
        reporter.metrics["dagger"] = [*done, figures]  # a rerun iteration replaces its old figures
        reporter.round = figures["iteration"] + 1

    def on_checkpoint(data: bytes) -> None:
        # Metrics are stored before the checkpoint, so they never lag behind what a resume replays.
        ctx.report(0.98 * reporter.round / reporter.rounds, reporter.metrics, force=True)
        ctx.save_checkpoint(data)

    return train_dagger(
        config,
        demos,
        env_id,
        options,
        seed=config.seed,
        on_epoch=reporter,
        on_iteration=on_iteration,
        on_checkpoint=on_checkpoint,
        resume=resume,
    )


def train_policy(ctx: JobContext) -> dict[str, Any]:
    params = TrainJobParams.model_validate(ctx.params)
    dataset = ctx.transaction("load dataset", lambda session: get_dataset(session, params.dataset_id))
    demos = load_demonstrations(ctx.store, dataset)
    config = params.config
    by_steps = config.max_steps is not None
    reporter = EpochReporter(ctx, config.max_steps or config.epochs, by_steps)
    reporter.metrics = dict(ctx.metrics)  # a redelivered job continues its metrics
    result = _fit(ctx, params, demos, tuple(dataset.goal_dims), reporter)
    metrics = {
        **reporter.metrics,
        "best_val_loss": result.best_val_loss,
        "best_epoch": result.best_epoch,  # the kept epoch: the curves mark it
        "notes": result.notes,
    }
    ctx.report(0.99, metrics, force=True)

    def publish(session: Session) -> dict[str, Any]:
        version = add_trained_version(
            session, store=ctx.store, params=params, job_id=ctx.job_id, dataset=dataset,
            policy=result.policy, metrics=metrics,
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
