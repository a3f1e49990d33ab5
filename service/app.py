"""The HTTP service: :func:`create_app` builds the FastAPI app; planning runs in worker processes
(``service.executor``), never on the event loop; jobs persist in the job store (``service.store``), scheduled by
``service.jobs.JobManager``. Routes live in ``service.routers``, their dependencies in ``service.deps``.

There is no module-level app: ``kinopt serve`` hands uvicorn a factory (``create_app`` with the ``Settings`` it
built), so importing this module starts nothing and reads no environment.

Errors are ``{"error": {"code", "message", "field"}}``: 401 no or bad API key, 404 unknown job, 409 job
already finished (or not yet, for a delete), 413 body too large, 422 bad input, 429 queue full (Retry-After),
503 shutting down, a worker died or the job store is unavailable (Retry-After), 504 no answer in time.
"""

from __future__ import annotations

import asyncio
import importlib
import logging
import os
from collections.abc import AsyncIterator, Callable
from contextlib import AbstractAsyncContextManager, asynccontextmanager

from fastapi import FastAPI

from kinopt import __version__
from kinopt.core.geometry.asset import ASSETS_DIR_ENV
from kinopt.service.assets import AssetStore
from kinopt.service.executor import Executor, LocalProcessExecutor, WorkerConfig
from kinopt.service.handlers import EXCEPTION_HANDLERS
from kinopt.service.jobs import JobManager
from kinopt.service.metrics import Metrics
from kinopt.service.middleware import middleware_stack
from kinopt.service.routers import assets, batches, jobs, meta, plan, plans
from kinopt.service.routers.docs import docs_router
from kinopt.service.settings import Settings
from kinopt.service.store import JobStore, open_store

# What reading and converting an upload or a request's mesh imports (``core.geometry.mesh.read_mesh``, the
# mesh queries' SciPy graph routines, FCL for the planner's checks).
ASSET_READER_MODULES = ("trimesh", "scipy.sparse.csgraph", "scipy.ndimage", "fcl")

log = logging.getLogger(__name__)


def create_app(
    settings: Settings | None = None, store: JobStore | None = None, executor: Executor | None = None
) -> FastAPI:
    """The app. ``store`` and ``executor`` default to SQLite at ``settings.db_path`` and a local process pool,
    both made when the app starts (its lifespan) and closed when it stops."""
    settings = settings or Settings()
    metrics = Metrics()  # one registry per app: several apps in one process (tests) do not collide
    app = FastAPI(
        title="kinopt",
        version=__version__,
        description="Minimum-time, verified kinodynamic trajectories for a drone in a known lab.",
        lifespan=_lifespan(settings, metrics, store, executor),
        exception_handlers=EXCEPTION_HANDLERS,
        middleware=middleware_stack(settings, metrics),
        # FastAPI's pages load their scripts from a CDN: /docs is served from the installed package instead
        docs_url=None,
        redoc_url=None,
    )
    app.state.settings = settings
    app.state.metrics = metrics
    app.state.assets = AssetStore(settings.asset_directory, settings.max_triangles, settings.max_points)
    # The workers (started later, inheriting the environment) find uploaded assets by id here; requests that
    # name files on the server's disk are refused at the edge (``service.limits.check_limits``).
    os.environ[ASSETS_DIR_ENV] = str(settings.asset_directory)
    for module in (meta, plan, jobs, plans, batches, assets):
        app.include_router(module.router)
    if settings.docs:
        app.include_router(docs_router(app.openapi_url or "/openapi.json", app.title))
    return app


def _import_asset_readers() -> None:
    for name in ASSET_READER_MODULES:
        importlib.import_module(name)


def _lifespan(
    settings: Settings, metrics: Metrics, store: JobStore | None, executor: Executor | None
) -> Callable[[FastAPI], AbstractAsyncContextManager[None]]:
    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        job_store: JobStore = (
            store
            if store is not None
            else await asyncio.to_thread(
                open_store,
                settings.store_url,
                settings.store_busy_timeout_s,
                settings.replica_lease_s,
                settings.replica_id,
            )
        )
        # The asset readers' libraries are imported now, not by the first upload or mesh request: importing
        # trimesh and its SciPy modules takes about 1.5 s, much of it in C code holding the interpreter's
        # lock, which held /healthz for 2.2 s behind an upload parsed in a worker thread.
        await asyncio.to_thread(_import_asset_readers)
        pool = executor or _executor(settings)
        manager = JobManager(job_store, pool, settings, metrics)
        app.state.manager = manager
        await manager.start()
        log.info(
            "kinopt %s: %d planning workers (%s), jobs in %s",
            __version__,
            pool.workers,
            settings.executor,
            _redacted(settings.store_url),
        )
        try:
            yield
        finally:
            await manager.stop()
            job_store.close()
            log.info("kinopt stopped")

    return lifespan


def _executor(settings: Settings) -> Executor:
    """The executor ``settings.executor`` names: the local process pool, or planner actors on Ray."""
    config = WorkerConfig.from_settings(settings)
    if settings.executor == "ray":
        from kinopt.service.ray_executor import RayExecutor  # ray: only when asked for

        return RayExecutor(settings.workers, settings.cancel_grace_s, config, settings.ray_address)
    return LocalProcessExecutor(settings.workers, settings.cancel_grace_s, config)


def _redacted(url: str) -> str:
    """A store URL for the log: without a password."""
    scheme, sep, rest = url.partition("://")
    if "@" in rest and ":" in rest.split("@", 1)[0]:
        user = rest.split("@", 1)[0].split(":", 1)[0]
        rest = f"{user}:***@{rest.split('@', 1)[1]}"
    return scheme + sep + rest
