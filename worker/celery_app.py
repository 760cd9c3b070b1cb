"""The Celery worker application: shared config, per-process torch threads, recovery sweep."""

from __future__ import annotations

import logging
import os

from celery.signals import worker_process_init, worker_ready

from app.config import get_settings
from app.db.session import make_engine, make_sessionmaker
from app.queue import make_celery, send_job
from app.storage import open_store

log = logging.getLogger(__name__)
settings = get_settings()
celery_app = make_celery(settings)
celery_app.conf.include = ["worker.tasks"]

_resources: dict = {}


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
    from learning.runtime import configure_torch, subnormals_flushed

    os.environ["OMP_NUM_THREADS"] = str(settings.torch_threads)
    configure_torch(settings.torch_threads)
    log.info(
        "pool process %d: torch threads %d, subnormals flushed: %s",
        os.getpid(), settings.torch_threads, "yes" if subnormals_flushed() else "NO",
    )


@worker_ready.connect
def _requeue_stale_jobs(**_: object) -> None:
    """Re-send running jobs whose heartbeat stopped: their worker was killed with them."""
    from worker.runner import stale_running_jobs

    factory, _store = resources()
    for job_id, kind in stale_running_jobs(factory, settings):
        log.warning("re-sending job %s (%s): its worker stopped sending heartbeats", job_id, kind)
        send_job(celery_app, kind, job_id)
