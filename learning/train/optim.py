"""The optimiser of the training loop: AdamW as one fused kernel call per step.

``torch.optim.AdamW(fused=True)`` runs the same kernel, but its ``step`` (parameter
grouping, per-parameter step counters, hooks) costs more than the kernel itself on a
small network - ``benchmarks/train_throughput.py`` prints both. So this calls the kernel
behind it, ``torch._fused_adamw_`` (from :mod:`learning.private_torch`, the one module of
private torch calls), directly with one shared step counter. ``tests/learning/test_loop.py``
checks it step for step against ``torch.optim.AdamW(fused=True)``, so a change in torch
fails a test.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from learning.private_torch import fused_adamw_

BETAS = (0.9, 0.999)
EPS = 1e-8


class FusedAdamW:
    """AdamW over ``params`` (their ``.grad``), with state tensors for checkpoints."""

    def __init__(self, params: Sequence[Tensor], *, lr: float, weight_decay: float) -> None:
        self.params = list(params)
        self.lr, self.weight_decay = lr, weight_decay
        self.exp_avg = [torch.zeros_like(p) for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p) for p in self.params]
        self.step_count = torch.zeros((), device=self.params[0].device if self.params else None)
        self._steps = [self.step_count] * len(self.params)  # one counter shared by all

    def step(self) -> None:
        """Update every parameter from its ``.grad``, then clear the grads (set to None)."""
        self.step_count.add_(1)
        grads = [p.grad for p in self.params]
        params, exp_avg, exp_avg_sq, steps = self.params, self.exp_avg, self.exp_avg_sq, self._steps
        if any(g is None for g in grads):  # parameters this step did not reach keep still
            kept = [i for i, g in enumerate(grads) if g is not None]
            params, exp_avg, exp_avg_sq = ([t[i] for i in kept] for t in (params, exp_avg, exp_avg_sq))
            grads, steps = [grads[i] for i in kept], steps[: len(kept)]
        fused_adamw_(
            params,
            grads,  # type: ignore[arg-type]
            exp_avg,
            exp_avg_sq,
            [],
            steps,
            lr=self.lr,
            beta1=BETAS[0],
            beta2=BETAS[1],
            weight_decay=self.weight_decay,
            eps=EPS,
            amsgrad=False,
            maximize=False,
        )
        for p in self.params:
            p.grad = None
