"""configure_torch: subnormals flushed (per thread, inherited by threads started later)."""

import threading

import torch

from learning.runtime import configure_torch, subnormals_flushed


def test_configure_torch_flushes_subnormals_for_this_and_later_threads():
    torch.set_flush_denormal(False)
    try:
        assert not subnormals_flushed()  # the measurement sees the difference
        configure_torch(1)
        assert subnormals_flushed()
        assert torch.get_num_threads() == 1
        seen: list[bool] = []
        thread = threading.Thread(target=lambda: seen.append(subnormals_flushed()))
        thread.start()
        thread.join(10)
        assert seen == [True]
    finally:
        configure_torch(1)
