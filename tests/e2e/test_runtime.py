"""The worker's pool processes run torch with subnormals flushed."""

from __future__ import annotations

import re
import time

POOL_LINE = re.compile(r"pool process (\d+): torch threads (\d+), subnormals flushed: (\w+)")


def test_worker_pool_processes_flush_subnormals(embedded_service):
    """The line is written by each pool process after fork, from its own measurement."""
    log = embedded_service.directory / "worker-0.log"
    deadline, lines = time.monotonic() + 60, []
    while time.monotonic() < deadline and not lines:
        lines = POOL_LINE.findall(log.read_text(errors="replace"))
        time.sleep(0.3)
    assert lines, embedded_service.logs()
    worker_pid = embedded_service.workers[0].pid
    for pid, threads, flushed in lines:
        assert int(pid) != worker_pid  # a forked pool child, not the parent
        assert (threads, flushed) == ("1", "yes")
