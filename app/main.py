"""The FastAPI application factory."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from functools import cache

from fastapi import APIRouter, Depends, FastAPI

from app.api import datasets, evaluations, health, jobs, keys, oip, policies, predict, rewards, training
from app.auth import require_key
from app.config import Settings, get_settings
from app.dashboard.routes import install_dashboard
from app.db.migrate import schema_problem
from app.db.session import KeptConnections, Transaction, make_engine, make_sessionmaker, reader
from app.docs import install_docs
from app.errors import install_handlers
from app.observability import install_metrics, mark_dead
from app.openapi import V1_PROBLEMS, install_problem_schema, problems
from app.queue import make_celery
from app.services.artifacts import sweep_orphans
from app.services.policies import PolicyCache
from app.services.rewards import RewardCache
from app.storage import open_store
from app.volumes import volumes
from learning.runtime import configure_torch

log = logging.getLogger("bcserve")


@cache
def v1_router() -> APIRouter:
    """The /v1 routes, built once per process: including a router without a prefix builds
    every route's dependency tree to check its path, and the result is kept in the router
    (a second app, e.g. each API test's, no longer pays for it)."""
    # Routes are matched in order, each a regex: the inference routes come first, so a predict
    # call is matched at once instead of after every other route (a third of its time).
    v1 = APIRouter(prefix="/v1", dependencies=[Depends(require_key)], responses=problems(*V1_PROBLEMS))
    v1.include_router(predict.router)
    v1.include_router(rewards.router)
    v1.include_router(evaluations.router)  # before datasets: /datasets/collect
    v1.include_router(datasets.router)
    v1.include_router(jobs.router)
    v1.include_router(training.router)
    v1.include_router(policies.router)
    v1.include_router(keys.router)
    return v1


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()
    settings.ensure_dirs()
    configure_torch(settings.torch_threads)  # predict shares the cores with workers

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        try:
            with app.state.connect() as conn:
                problem = schema_problem(conn)
        except Exception as exc:  # unreachable now: /readyz says so until it comes back
            log.warning("database not reachable at start: %s", exc)
        else:
            if problem:
                raise RuntimeError(problem)  # refuse to serve on a schema the code does not match
            try:  # what a killed process left behind
                with Transaction(app.state.sessionmaker) as session:
                    sweep_orphans(
                        session=session, store=app.state.store, older_than_s=settings.sweep_orphans_after_s
                    )
            except Exception as exc:  # e.g. the store is unreachable now: /readyz says so
                log.warning("orphan sweep skipped: %s", exc)
        if not app.state.auth_enabled:
            log.warning("BCSERVE_API_KEYS is not set: no authentication, loopback only")
        yield
        mark_dead()
        app.state.serving_connections.close()
        app.state.engine.dispose()
        app.state.serving_engine.dispose()

    app = FastAPI(
        title="bcserve",
        version="0.1.0",
        description="Behavioral Cloning as a service: demonstrations in, evaluated policies out.",
        lifespan=lifespan,
        docs_url=None,  # install_docs serves them from local assets
        redoc_url=None,
    )
    app.state.settings = settings
    app.state.auth_enabled = bool(settings.parsed_api_keys())
    app.state.engine = make_engine(settings.database_url)
    app.state.sessionmaker = make_sessionmaker(app.state.engine)
    app.state.read_sessionmaker = make_sessionmaker(reader(app.state.engine))  # GETs, key lookups
    # The predict hot path reads on the event loop from its own pool: request sessions that
    # wait on SQLite's write lock (uploads under load) can exhaust the main pool, and a checkout
    # waiting on the loop then stalled every request until the lock's busy timeout (503s).
    app.state.serving_engine = make_engine(settings.database_url)
    app.state.serving_connections = KeptConnections(reader(app.state.serving_engine))
    app.state.connect = app.state.serving_connections  # Core connections, reads only, kept open
    app.state.store = open_store(settings.artifact_url, data_dir=settings.data_dir)
    app.state.volumes = volumes(settings)
    app.state.celery = make_celery(settings)
    app.state.policy_cache = PolicyCache(app.state.store, settings.policy_cache_size)
    app.state.reward_cache = RewardCache(app.state.store, settings.policy_cache_size)

    install_handlers(app)
    app.include_router(v1_router())
    app.include_router(oip.router, dependencies=[Depends(require_key)])
    app.include_router(oip.health_router)  # probes, like /healthz and /readyz
    app.add_middleware(predict.PredictShortcut)  # before install_metrics: inside its middleware
    install_metrics(app)
    install_docs(app)
    app.include_router(health.router)
    install_dashboard(app)
    install_problem_schema(app)
    return app
