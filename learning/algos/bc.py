"""Behavioural cloning: supervised training of a policy of any family on demonstrations.

``train_bc`` prepares the data once (episode split, hindsight goals, normalisation,
augmentation, sequence windows: ``learning.train.preparation``) as whole-dataset tensors,
builds the model of ``config.policy_type`` (``learning.models.registry``) and runs the one
training loop (``learning.train.loop``). Checkpoints: ``learning.train.checkpoints``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import torch

from learning.algos.jobs import Algorithm, EpochReporter, JobHooks, Requirements, RunInputs
from learning.data.demonstrations import Demonstrations
from learning.runtime import describe_device
from learning.serving.policy import Policy
from learning.train import checkpoints
from learning.train.config import TrainConfig
from learning.train.execution import choose_execution
from learning.train.loop import EpochMetrics, Trainer, TrainState
from learning.train.preparation import check_inputs, prepare

if TYPE_CHECKING:
    from learning.irl.reward import LearnedReward


@dataclass(frozen=True)
class TrainResult:
    """The outcome of ``train_bc``."""

    policy: Policy
    """The policy with the best-validation-loss weights (the last ones without validation)."""
    history: list[dict]
    """``EpochMetrics.to_dict()`` of every epoch, in order."""
    best_val_loss: float | None
    """Validation loss of the kept weights; None without validation."""
    best_epoch: int
    """Epoch (1-based) whose weights were kept."""
    steps: int
    """Gradient steps taken."""
    notes: tuple[str, ...]
    """Decisions worth telling the user (split fallback, constant features, early stop...)."""
    reward: LearnedReward | None = None
    """The reward an inverse RL algorithm learnt, stored beside the policy."""


@dataclass(frozen=True)
class BcOptions:
    """Plain BC takes no options."""


def train_bc(
    config: TrainConfig,
    demos: Demonstrations,
    *,
    goal_dims: Sequence[int] = (),
    on_epoch: Callable[[EpochMetrics, TrainState], None] | None = None,
    resume: bytes | None = None,
    checkpoint_every: int = 1,
    device: torch.device | str = "cpu",
) -> TrainResult:
    """Train a BC policy on ``demos``; see the module docstring for how.

    ``goal_dims`` makes the policy goal-conditioned by hindsight relabelling: the goal of
    every transition is the observation at the LAST step of its episode, at ``goal_dims``
    (deterministic, so validation losses compare across epochs). ``on_epoch`` is called
    after every epoch; an exception it raises stops training and propagates. ``resume``
    takes ``TrainState.to_bytes()`` output of the same config and data and continues
    exactly where it stopped (bit for bit on the same device). ``device`` trains there (the
    worker's ``BCSERVE_DEVICE``); the returned policy is on the CPU either way, and the notes
    say which device trained it.
    """
    if not isinstance(checkpoint_every, int) or checkpoint_every < 1:
        raise ValueError(f"checkpoint_every: must be an integer >= 1, got {checkpoint_every!r}")
    goal_dims = check_inputs(config, demos, goal_dims)
    generator = torch.Generator().manual_seed(config.seed)
    spec, model, data = prepare(config, demos, goal_dims, generator)
    fingerprint = checkpoints.training_fingerprint(config, demos, goal_dims)
    trainer = Trainer(config, model, data, generator, fingerprint, device=device)
    if resume is not None:
        trainer.restore(resume)
    trainer.run(on_epoch, checkpoint_every)
    trainer.load_best()
    execution = choose_execution(config, trainer)  # a chunked family's default, unless the request set it
    model.to("cpu")  # served (and stored as safetensors) from CPU tensors
    if execution is not None:
        spec = replace(spec, options={**spec.options, **execution.options})
    chosen = () if execution is None or execution.note is None else (execution.note,)
    # why training stopped stays the last note
    notes = (*data.notes, f"trained on {describe_device(trainer.device)}", *chosen, *trainer.notes)
    return TrainResult(
        policy=Policy(replace(spec, extra={"train_config": config.to_dict()}), model),
        history=list(trainer.history),
        best_val_loss=trainer.best_val_loss,
        best_epoch=trainer.best_epoch,
        steps=trainer.step,
        notes=notes,
    )


def run(inputs: RunInputs, hooks: JobHooks) -> TrainResult:
    """A BC job: checkpointed every few seconds of epochs, resumed at the last checkpoint."""
    assert inputs.demos is not None  # the route checked
    return train_bc(
        inputs.config, inputs.demos, goal_dims=inputs.goal_dims,
        on_epoch=EpochReporter(hooks), resume=hooks.load_checkpoint(),
        device=inputs.device,
    )


ALGORITHM = Algorithm(
    name="bc",
    summary="Behavioural cloning: supervised learning of the dataset's actions (any family, "
    "goal-conditioned datasets included).",
    options=BcOptions,
    requires=Requirements(goals=True),
    run=run,
)
