"""What every training algorithm shares: its registry entry, its inputs, and the job hooks it
reports through (progress, metrics, checkpoints), so one worker handler runs them all.

An algorithm is one module (``bc``, ``bco``, ``dagger``, ``airl``, ``rl``) defining its options
dataclass and an ``Algorithm`` entry; ``learning.algos.registry`` lists the entries, and the
routes (what a request needs), the worker (``run``) and ``/docs`` read them there.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal, Protocol

from learning.data.demonstrations import Demonstrations
from learning.train.config import TrainConfig

if TYPE_CHECKING:
    from learning.algos.bc import TrainResult
    from learning.irl.reward import LearnedReward


class JobHooks(Protocol):
    """The job an algorithm runs in: the worker's ``JobContext`` behind a narrow face."""

    metrics: dict[str, Any]
    """The job's metrics so far (a resumed job continues them); ``report`` stores them."""

    def report(self, fraction: float, *, force: bool = False) -> None:
        """Store progress (0..1 of the algorithm's work) and ``metrics``; raises to stop the job."""

    def checkpoint_due(self) -> bool:
        """Whether enough time has passed since the last checkpoint to write another."""

    def save_checkpoint(self, data: bytes) -> None:
        """Keep ``data`` as the job's checkpoint (after the metrics it matches are stored)."""

    def load_checkpoint(self) -> bytes | None:
        """The checkpoint a redelivered job resumes from, or None."""


@dataclass(frozen=True)
class RunInputs:
    """Everything a job hands its algorithm."""

    config: TrainConfig
    options: Any
    """The algorithm's options dataclass."""
    demos: Demonstrations | None = None
    """The dataset's demonstrations (None for algorithms that take no dataset)."""
    env_id: str | None = None
    goal_dims: tuple[int, ...] = ()
    reward: LearnedReward | None = None
    """A stored learned reward to train on (``rl``)."""
    device: Any = "cpu"
    """Where to train (a ``torch.device`` or its name): the worker's ``BCSERVE_DEVICE``,
    resolved (``learning.runtime.resolve_device``). The IRL loops (``airl``, ``gail``, ``rl``)
    train on the CPU whatever it says."""


@dataclass(frozen=True)
class Requirements:
    """What a request for the algorithm must bring; the route checks them before queueing."""

    dataset: bool = True
    """Trains from a dataset (``rl`` takes a stored reward instead)."""
    actions: Literal["required", "none"] = "required"
    """The dataset's actions: required, or none (observation-only, BCO)."""
    env: bool = False
    """Needs an ``env_id`` to interact with."""
    expert: bool = False
    """Needs a built-in expert for the env."""
    goals: bool = False
    """Accepts goal-conditioned datasets."""
    reward: bool = False
    """Takes a stored learned reward (``reward: {"policy", "version"?}``)."""
    continuous_actions: bool = False
    """Only continuous (Box) action spaces."""


@dataclass(frozen=True)
class Algorithm:
    """One training algorithm: its name, options, what it needs and how it runs in a job."""

    name: str
    summary: str
    """One line for ``/docs`` and the dashboard."""
    options: type
    """Its options dataclass (fields made by ``learning.checks.bounded``)."""
    requires: Requirements
    run: Callable[[RunInputs, JobHooks], TrainResult]
    """Runs it in a job, resuming from ``hooks.load_checkpoint()`` when there is one."""
    job_kind: str = "train"
    """The job kind (and Celery task name) a request creates."""


SCALAR_METRICS = ("epoch", "step", "total_steps", "best_val_loss", "best_epoch", "samples_per_s")
"""Epoch figures kept as the latest value, not as a series."""


class EpochReporter:
    """Turns ``train_bc``'s per-epoch numbers into job metrics, progress and periodic checkpoints."""

    def __init__(self, hooks: JobHooks) -> None:
        self.hooks = hooks
        self.round, self.rounds = 0, 1  # DAgger iterations: each trains all epochs again
        self.checkpointing = True
        self.first_epoch: int | None = None

    def __call__(self, epoch_metrics: Any, state: Any) -> None:
        metrics, row = self.hooks.metrics, dataclasses.asdict(epoch_metrics)
        if self.first_epoch is None:
            self.first_epoch = row["epoch"]
            if self.first_epoch > 1 and self.rounds == 1:  # continued from a checkpoint
                metrics.setdefault("resumed_at_epoch", []).append(self.first_epoch)
        for key, value in row.items():
            if key in SCALAR_METRICS or value is None:
                continue
            series = metrics.setdefault(key, [])
            del series[row["epoch"] - 1 :]  # after a resume, replace the replayed epochs
            series.append(value)
        metrics.update(
            epoch=row["epoch"],
            step=row.get("step"),
            best_val_loss=row.get("best_val_loss"),
            best_epoch=row.get("best_epoch"),
            samples_per_s=row.get("samples_per_s"),
        )
        fraction = (self.round + min(row["step"] / max(row["total_steps"], 1), 1.0)) / self.rounds
        checkpoint = self.checkpointing and self.hooks.checkpoint_due()
        # Metrics are stored before the checkpoint, so they never lag behind what a resume replays.
        self.hooks.report(0.98 * fraction, force=checkpoint)
        if checkpoint:
            self.hooks.save_checkpoint(state.to_bytes())

