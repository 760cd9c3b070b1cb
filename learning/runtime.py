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


class DeviceUnavailable(ValueError):
    """``BCSERVE_DEVICE`` names a device this process does not have."""


def resolve_device(setting: str) -> torch.device:
    """The device training uses for a ``BCSERVE_DEVICE`` value: ``auto`` is ``cuda:0`` when
    torch sees a CUDA device, else ``cpu``; an explicit ``cuda`` / ``cuda:N`` this process does
    not have raises ``DeviceUnavailable`` (never a silent CPU fallback).

    It initialises the CUDA driver where there is one: call it in the process that trains (a
    worker's pool process, after the fork), or in one that is about to ``exec``.
    """
    kind, _, index = setting.partition(":")
    if setting not in ("auto", "cpu", "cuda") and not (kind == "cuda" and index.isdigit()):
        raise ValueError(f"BCSERVE_DEVICE: must be auto, cpu, cuda or cuda:N, got {setting!r}")
    if setting == "cpu":
        return torch.device("cpu")
    available = torch.cuda.is_available()
    if setting == "auto":
        return torch.device("cuda", 0) if available else torch.device("cpu")
    if not available:
        why = "torch sees no CUDA device (driver, CUDA_VISIBLE_DEVICES?)"
        if torch.version.cuda is None:
            why = "this torch is a CPU-only build"
        raise DeviceUnavailable(
            f"BCSERVE_DEVICE={setting}: no CUDA device in this worker ({why}; torch {torch.__version__}); "
            "set BCSERVE_DEVICE=auto to train on a GPU where there is one and on the CPU elsewhere"
        )
    count = torch.cuda.device_count()
    if int(index or 0) >= count:
        raise DeviceUnavailable(f"BCSERVE_DEVICE={setting}: this worker sees {count} CUDA device(s)")
    return torch.device("cuda", int(index or 0))


def describe_device(device: torch.device) -> str:
    """``cpu``, or ``cuda:0 (<its name>)``: what training notes say trained a policy."""
    if device.type != "cuda":
        return str(device)
    return f"{device} ({torch.cuda.get_device_name(device)})"


def device_generator(device: torch.device, seed: int) -> torch.Generator:
    """A random stream on ``device`` (noise, dropout and shift draws happen where their tensors
    live; a CPU generator cannot fill a CUDA tensor)."""
    return torch.Generator(device=device).manual_seed(seed)
