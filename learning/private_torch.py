"""The private torch calls of the training loop's hot path, all in this one module.

Each costs more through its public wrapper than the work it wraps on a small network on a
CPU (one MLP step is ~0.6 ms; ``benchmarks/train_throughput.py`` measures the loop), and
each has a test in ``tests/learning/test_loop.py`` (``TestPrivateTorch``,
``TestFusedAdamW``) that fails when torch changes it:

- ``fused_adamw_``: the kernel behind ``torch.optim.AdamW(fused=True)``, whose ``step``
  (parameter grouping, per-parameter step counters, hooks) costs more than the kernel;
- ``backward(loss, grad)``: the autograd engine's ``run_backward``, what ``loss.backward``
  ends in, without the Python of ``torch.autograd.backward`` (gradient checks,
  ``ones_like``, a context copy for device threads, a logging-level probe): 80-160 us of
  thread CPU time a step on this 2-core box under load (small config, one member);
- ``apply(function, *args)``: ``torch.autograd.Function.apply`` without its functorch
  argument unwrapping (a generator over every argument), when no functorch transform is
  active; under a transform it is the public ``apply``.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

fused_adamw_ = torch._fused_adamw_

_ENGINE = torch.autograd.Variable._execution_engine  # type: ignore[attr-defined]
_FUNCTION_APPLY = torch._C._FunctionBase.__dict__["apply"]
_TRANSFORMS_ACTIVE = torch._C._are_functorch_transforms_active


def backward(loss: Tensor, grad: Tensor) -> None:
    """``loss.backward(grad)``: accumulate d(loss)/d(leaf) into every leaf's ``.grad``.

    ``grad`` has the shape and dtype of ``loss`` (a 0-dim one for a scalar loss); the graph
    is freed. A loss that does not require grad raises, as ``loss.backward`` does.
    """
    _ENGINE.run_backward((loss,), (grad,), False, False, (), allow_unreachable=True, accumulate_grad=True)


def apply(function: type[torch.autograd.Function], *args: Any) -> Any:
    """``function.apply(*args)`` for an ``autograd.Function`` without ``setup_context``."""
    if _TRANSFORMS_ACTIVE():
        return function.apply(*args)
    return _FUNCTION_APPLY.__get__(None, function)(*args)
