"""The Celery worker application: shared config, per-process torch threads, the job reaper."""

from __future__ import annotations

import logging
import os

from celery.signals import worker_process_init, worker_ready, worker_shutdown

from app.config import get_settings
from app.db.session import make_engine, make_sessionmaker
from app.queue import make_celery, send_job
from app.storage import open_store
from worker.reaper import Reaper

log = logging.getLogger(__name__)
settings = get_settings()
celery_app = make_celery(settings)
celery_app.conf.include = ["worker.tasks"]

_resources: dict = {}
_reaper: list[Reaper] = []


def resources():  # type: ignore[no-untyped-def]
    """(sessionmaker, store) of this process, made after fork so no connection is shared."""
    if not _resources or _resources["pid"] != os.getpid():
        engine = make_engine(settings.database_url)
        _resources.update(
            pid=os.getpid(),
            factory=make_sessionmaker(engine),
            store=open_store(settings.artifact_url, data_dir=settings.data_dir),
        )
    return _resources["factory"], _resources["store"]


@worker_process_init.connect
def _init_process(**_: object) -> None:
    # In each pool process, after fork: never in the parent, whose threads would not survive.
    from learning.runtime import (
        DeviceUnavailable,
        configure_torch,
        describe_device,
        resolve_device,
        subnormals_flushed,
    )

    os.environ["OMP_NUM_THREADS"] = str(settings.torch_threads)
    configure_torch(settings.torch_threads)
    try:  # here, after the fork: CUDA does not survive one
        device = describe_device(resolve_device(settings.device))
    except DeviceUnavailable as exc:  # bcserve worker refuses to start so; a bare celery gets here
        log.error("pool process %d: %s; its training jobs will fail", os.getpid(), exc)
        device = "none"
    log.info(
        "pool process %d: torch threads %d, subnormals flushed: %s, training device: %s",
        os.getpid(), settings.torch_threads, "yes" if subnormals_flushed() else "NO", device,
    )


@worker_ready.connect
def _start_reaper(**_: object) -> None:
    """In the worker's main process, for as long as it runs (its first sweep is at once)."""
    reaper = Reaper(settings, lambda kind, job_id: send_job(celery_app, kind, job_id))
    reaper.start()
    _reaper.append(reaper)
    log.info(
        "job reaper: every %gs, re-sends running jobs silent for %gs and queued jobs unclaimed for %gs",
        settings.reap_every_s,
        settings.stale_job_after_s,
        settings.queued_job_resend_after_s,
    )


@worker_shutdown.connect
def _stop_reaper(**_: object) -> None:
    while _reaper:
        _reaper.pop().stop()
