"""Process-wide torch settings: every process that runs torch calls ``configure_torch`` once."""

from __future__ import annotations

import torch

try:
    from threadpoolctl import threadpool_limits
except ImportError:  # a virtualenv made before it was a dependency: numpy's BLAS keeps its default
    threadpool_limits = None

SUBNORMAL = 1e-39
"""Below float32's smallest normal number (1.18e-38)."""


def configure_torch(threads: int) -> None:
    """Flush subnormal floats to zero; ``threads`` intra-op threads and one inter-op thread,
    and as many for numpy's BLAS (the numpy forward of small predict batches, which would
    otherwise wake a thread per core for a 1 x 256 x 256 product).

    Subnormals appear as training converges (saturated softmax gradients, Adam's second
    moments) and x86 float units are many times slower on them: 10 CartPole demos trained
    4x faster with them flushed. The flag is per thread and threads inherit it from the
    thread that starts them, so call this in the main thread before torch starts its pool.
    """
    torch.set_flush_denormal(True)
    torch.set_num_threads(threads)
    if threadpool_limits is not None:
        threadpool_limits(threads, user_api="blas")
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already set, or the inter-op pool already started, in this process
        pass


def subnormals_flushed() -> bool:
    """Whether this thread's float arithmetic flushes subnormals to zero (measured)."""
    return torch.tensor([SUBNORMAL]).mul(1.0).item() == 0.0
