"""Job handlers: what each kind of job does between claim and finish."""

from __future__ import annotations

import dataclasses
import time
from typing import Any

from sqlalchemy.orm import Session

from app.db.models import Dataset, Evaluation, PolicyVersion
from app.db.registry import add_policy_version
from app.storage import ArtifactStore
from learning.algos import dagger_state
from learning.algos.bc import train_bc
from learning.algos.bco import train_bco
from learning.algos.dagger import train_dagger
from learning.data import loading, quality
from learning.data.demonstrations import ActionSpec, Demonstrations
from learning.envs import rollout
from learning.envs.chunk_execution import Execution
from learning.envs.experts import get_expert
from learning.serving.actor import policy_actor
from learning.serving.policy import Policy as LoadedPolicy
from learning.train.config import TrainConfig
from worker.runner import JobContext

# --- loading ---------------------------------------------------------------------------


def load_dataset(ctx: JobContext, dataset_id: str) -> tuple[Dataset, Demonstrations]:
    dataset = ctx.transaction("load dataset", lambda session: session.get(Dataset, dataset_id))
    if dataset is None:
        raise LookupError(f"dataset {dataset_id} was deleted before the job ran")
    return dataset, read_demos(ctx.store, dataset)


def read_demos(store: ArtifactStore, dataset: Dataset) -> Demonstrations:
    """The canonical arrays of a dataset, with the action spec stored at upload."""
    demos, _ = loading.load_demonstrations(store.local_path(dataset.arrays_sha256))
    return dataclasses.replace(demos, action_spec=ActionSpec.from_dict(dataset.action))


def load_policy(store: ArtifactStore, version: PolicyVersion) -> LoadedPolicy:
    weights = store.read_bytes(version.weights_sha256)
    config = store.read_bytes(version.config_sha256).decode()
    return LoadedPolicy.from_files(weights, config)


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
            if key in ("epoch", "step", "best_val_loss", "samples_per_s") or value is None:
                continue
            series = self.metrics.setdefault(key, [])
            del series[row["epoch"] - 1 :]  # after a resume, replace the replayed epochs
            series.append(value)
        self.metrics.update(
            epoch=row["epoch"],
            step=row.get("step"),
            best_val_loss=row.get("best_val_loss"),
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


def publish_version(
    session: Session,
    *,
    ctx: JobContext,
    dataset: Dataset,
    policy: LoadedPolicy,
    metrics: dict[str, Any],
) -> dict[str, Any]:
    """Store the weights and add the next version of the policy named in the job."""
    params = ctx.params
    weights, config_json = policy.to_files()
    version = add_policy_version(
        session,
        policy_name=params["policy_name"],
        job_id=ctx.job_id,
        dataset_id=dataset.id,
        dataset_arrays_sha256=dataset.arrays_sha256,
        algorithm=params["algorithm"],
        config={**params["config"], "preset": params.get("preset")},
        observation_dim=dataset.observation_dim,
        action=policy.spec.action.to_dict(),
        goal_dims=list(dataset.goal_dims),
        ensemble_size=policy.spec.ensemble_size,
        env_id=params.get("env_id"),
        metrics=metrics,
        weights_sha256=ctx.store.put_bytes(weights),
        config_sha256=ctx.store.put_bytes(config_json.encode()),
    )
    return {"policy": version.policy_name, "version": version.version}


def _fit(ctx: JobContext, config: TrainConfig, demos: Demonstrations, goal_dims: tuple, reporter):  # type: ignore[no-untyped-def]
    """Run the job's algorithm, resuming from the job's checkpoint if it has one (BC and BCO
    at the last checkpointed epoch, DAgger after its last finished iteration)."""
    params, options = ctx.params, ctx.params.get("options") or {}
    algorithm = params["algorithm"]
    if algorithm == "bco":
        return train_bco(
            config,
            demos,
            params["env_id"],  # the route requires one for bco
            seed=config.seed,
            on_epoch=reporter,
            resume=ctx.load_checkpoint(),
            **options,
        )
    if algorithm == "dagger":
        return _dagger(ctx, config, demos, reporter)
    return train_bc(config, demos, goal_dims=goal_dims, on_epoch=reporter, resume=ctx.load_checkpoint())


def _dagger(ctx: JobContext, config: TrainConfig, demos: Demonstrations, reporter: EpochReporter):  # type: ignore[no-untyped-def]
    """DAgger, checkpointed after every iteration (not within one: each retrains from scratch)."""
    params, options = ctx.params, ctx.params.get("options") or {}
    reporter.rounds, reporter.checkpointing = options.get("iterations", 5), False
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
        params["env_id"],
        seed=config.seed,
        on_epoch=reporter,
        on_iteration=on_iteration,
        on_checkpoint=on_checkpoint,
        resume=resume,
        **options,
    )


def train_policy(ctx: JobContext) -> dict[str, Any]:
    params = ctx.params
    dataset, demos = load_dataset(ctx, params["dataset_id"])
    config = TrainConfig.from_dict(params["config"])
    by_steps = config.max_steps is not None
    reporter = EpochReporter(ctx, config.max_steps or config.epochs, by_steps)
    reporter.metrics = dict(ctx.metrics)  # a redelivered job continues its metrics
    result = _fit(ctx, config, demos, tuple(dataset.goal_dims), reporter)
    metrics = {**reporter.metrics, "best_val_loss": result.best_val_loss, "notes": result.notes}
    ctx.report(0.99, metrics, force=True)
    return ctx.finish(
        lambda session: publish_version(
            session, ctx=ctx, dataset=dataset, policy=result.policy, metrics=metrics
        )
    )


# --- evaluation and collection -------------------------------------------------------
# A redelivered evaluation or collection restarts from zero rather than resuming: its
# rollouts are seeded, so the rerun gives the same numbers (and the same arrays, stored under
# the same content hash), and its one row (Evaluation, Dataset) is written only by the
# delivery holding the lease, in the transaction that marks the job succeeded.


def evaluate_policy(ctx: JobContext) -> dict[str, Any]:
    params = ctx.params

    def read(session: Session) -> tuple[PolicyVersion | None, Dataset | None]:
        version = session.get(PolicyVersion, params["policy_version_id"])
        dataset = session.get(Dataset, version.dataset_id) if version and version.dataset_id else None
        return version, dataset

    version, dataset = ctx.transaction("load policy", read)
    if version is None:
        raise LookupError(f"policy version {params['policy_version_id']} no longer exists")
    policy = load_policy(ctx.store, version)
    env_id, episodes = params["env_id"], params["episodes"]
    seed, max_steps = params["seed"], params.get("max_steps")

    execution = None
    if params.get("execute_steps") is not None or params.get("temporal_ensemble") is not None:
        execution = Execution(params.get("execute_steps") or 1, params.get("temporal_ensemble"))
    actor = policy_actor(policy, execution=execution, seed=seed)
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
        session.add(
            Evaluation(
                policy_version_id=version.id,
                job_id=ctx.job_id,
                env_id=env_id,
                episodes=episodes,
                seed=seed,
                result=summary,
            )
        )
        return summary

    return ctx.finish(store_evaluation)


def collect_demos(ctx: JobContext) -> dict[str, Any]:
    params = ctx.params
    env_id = params["env_id"]
    demos = rollout.collect(
        get_expert(env_id),
        env_id,
        episodes=params["episodes"],
        seed=params["seed"],
        max_steps=params.get("max_steps"),
        on_progress=lambda f: ctx.report(0.9 * f),
    )
    staged = ctx.store.temp_file()
    try:
        loading.save_canonical(demos, staged)
        size = staged.stat().st_size
        sha = ctx.store.put_file(staged)
    finally:
        staged.unlink(missing_ok=True)
    stats = quality.describe(demos)

    def add_dataset(session: Session) -> dict[str, Any]:
        dataset = Dataset.from_description(
            stats,
            name=params["name"],
            env_id=env_id,
            format="npz",
            goal_dims=[],
            warnings=quality.warnings(demos, env_id),
            sha256=sha,
            size_bytes=size,
            arrays_sha256=sha,
        )
        session.add(dataset)
        session.flush()
        return {
            "dataset_id": dataset.id,
            "mean_return": (stats["episode_return"] or {}).get("mean"),
        }

    return ctx.finish(add_dataset)
