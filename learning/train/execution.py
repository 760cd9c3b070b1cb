"""A chunked policy's default execution, chosen at the end of training from its data.

ACT's temporal ensembling executes the action that chunks predicted over the last steps agree
on. That pays where the demonstrations are not a precise function of the current state (they
act several ways in one state, pause for a random while, are noisy: ACT's human
teleoperation) and costs where the task needs the current state's precise feedback (a balance
task: the old chunks lag behind a disturbance). Over 3 training seeds
(``benchmarks/families_quality.py``), act with temporal ensembling 0.01 against re-planning
every step: bimodal / pausing Reacher success 0.93 / 0.92 against 0.78 / 0.80, Pendulum-v1
0.57 against 0.94 and InvertedPendulum-v5 0.08 against 1.00 normalised.

``choose_execution`` tells the two apart with the statistic ``residual``: the served first
action's mean squared error on the validation windows over the variance of the demonstrated
first actions there (1 - R^2, averaged over action dimensions). At or above
``SMOOTHING_THRESHOLD`` (0.3) the family's ``SMOOTHED_EXECUTION`` is stored as its default,
below it ``execute_steps`` 1. act with its defaults, training seeds 0 / 1 / 2: bimodal
Reacher 0.61 / 0.80 / 0.39, pausing Reacher 0.79 / 0.73 / 0.55; Pendulum-v1 0.10 / 0.21 /
0.17, InvertedPendulum-v5 0.0001 / 0.08 / 0.0001, Reacher-v5's expert 0.05 / 0.04 / 0.09.

What did not separate them: the error of the chunk's later steps relative to its first (act,
seed 0: 0.22 / 0.95 on the Reacher sets, 4.9 on Pendulum-v1 but 0.20 on InvertedPendulum-v5,
whose demonstrations settle and are as predictable open-loop as closed-loop: what fails there
is the lag behind a disturbance, which demonstrations without disturbances do not show), and
this statistic on diffusion's sampled first action (Pendulum-v1 0.30 / 0.63 / 0.60 against
bimodal Reacher 0.56 / 0.64 / 0.39), so diffusion keeps re-planning every step by default.

A request that sets ``execute_steps`` or ``temporal_ensemble`` keeps what it set; without
validation episodes (``val_split`` 0), and on datasets with cameras, nothing is measured and
the policy re-plans every step: the statistic was not measured on camera data, where a
1000-step act policy of InvertedPendulumPixels-v0 (history 1) scored 1.000 normalised
re-planning every step and 0.025 with temporal ensembling 0.01.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch

from learning.models.base import Batch
from learning.models.windows import window_batch
from learning.runtime import device_generator
from learning.train.config import TrainConfig
from learning.train.loop import Trainer

SMOOTHING_THRESHOLD = 0.3
"""``residual`` at or above which chunks are smoothed (the family's ``SMOOTHED_EXECUTION``)."""
MAX_ROWS = 4096
"""Validation rows scored (evenly strided): one forward pass (diffusion: one DDIM sampling)."""
RECEDING = {"execute_steps": 1, "temporal_ensemble": None}


@dataclass(frozen=True)
class ExecutionChoice:
    """The default execution a trained chunked policy stores, and why."""

    options: dict[str, Any]
    """``execute_steps`` and ``temporal_ensemble``, as the spec's options store them."""
    residual: float | None
    """The statistic measured (None: nothing was measured)."""
    note: str | None
    """What was chosen and the figure it was chosen by, for the training notes (None: nothing
    was chosen: the request's or the family's fixed default)."""


def choose_execution(config: TrainConfig, trainer: Trainer) -> ExecutionChoice | None:
    """The default execution of the policy ``trainer`` trained (its kept weights loaded, still on
    its device), or None for a family that predicts single actions."""
    family = config.family_options
    model = trainer.model
    if model.discrete or "execute_steps" not in family.option_names():
        return None
    options = family.to_dict()
    steps, ensemble = options["execute_steps"], options.get("temporal_ensemble")
    if steps is not None or ensemble is not None:  # the request's own (or the family's fixed default)
        return ExecutionChoice({"execute_steps": steps or 1, "temporal_ensemble": ensemble}, None, None)
    smoothed = type(family).SMOOTHED_EXECUTION
    if smoothed is None or model.chunk_size == 1:  # nothing to choose
        return ExecutionChoice(dict(RECEDING), None, None)
    if trainer.data.frames is not None:
        note = "execution: re-plans every step (execute_steps 1): not chosen from camera data (unmeasured)"
        return ExecutionChoice(dict(RECEDING), None, note)
    residual = first_action_residual(trainer, config.seed)
    if residual is None:
        note = "execution: re-plans every step (execute_steps 1): no validation episodes to choose by"
        return ExecutionChoice(dict(RECEDING), None, note)
    figure = (
        f"the served first action's validation error is {residual:.3g} of the demonstrated actions' variance"
    )
    if residual >= SMOOTHING_THRESHOLD:
        options = {**RECEDING, **smoothed}
        options["execute_steps"] = min(options["execute_steps"], model.chunk_size)
        how = (
            f"temporal ensembling {options['temporal_ensemble']:g} (temporal_ensemble)"
            if options["temporal_ensemble"] is not None
            else f"{options['execute_steps']} actions per chunk (execute_steps {options['execute_steps']})"
        )
        why = f">= {SMOOTHING_THRESHOLD}: demonstrations that act several ways, pause or are noisy"
    else:
        options, how = dict(RECEDING), "re-plans every step (execute_steps 1)"
        why = f"< {SMOOTHING_THRESHOLD}: precise state feedback"
    return ExecutionChoice(options, residual, f"execution: {how}, chosen from the data: {figure} ({why})")


def first_action_residual(trainer: Trainer, seed: int) -> float | None:
    """1 - R^2 of the served first action on (at most ``MAX_ROWS``) validation windows, averaged
    over the action dimensions that vary there; None without validation rows."""
    data, model = trainer.data, trainer.model
    if data.val_x is None or data.val_y is None:
        return None
    n = data.val_x.shape[0]
    rows = torch.arange(0, n, -(-n // MAX_ROWS))[None]  # (1, R)
    # the loop's own gathering of windows and frames, as its validation passes use it
    xs, ys, mask, frame_rows = trainer._gather(
        data.val_x, data.val_y, data.val_windows, data.val_frames, rows
    )
    images = None if frame_rows is None else trainer._images(frame_rows, shift=False)
    xs, ys = trainer._to_device(xs), trainer._to_device(ys)
    mask = None if mask is None else trainer._to_device(mask)
    with torch.no_grad():
        batch = model.encode(Batch(xs, ys, mask, None, training=False, images=images))
        window, actions, _ = window_batch(batch)  # (R, H+1, in), (R, C, A)
        served = model.served_chunks(window, device_generator(window.device, seed))  # (R, C, A)
        target = actions[:, 0]  # (R, A)
        variance = target.var(dim=0, correction=0)  # (A,)
        error = (served[:, 0] - target).square().mean(dim=0)  # (A,)
        varies = variance > 1e-8
        if not bool(varies.any()):
            return 0.0  # constant actions: nothing to smooth
        residual = float((error[varies] / variance[varies]).mean())
    return residual if math.isfinite(residual) else None
