"""Service settings from ``KINOPT_*`` environment variables (pydantic-settings); docs/service.md lists them.

The only place the service reads its configuration: the app, the job manager and the worker processes get a
``Settings`` (or the values they need from it) passed in.
"""

from __future__ import annotations

import os
from pathlib import Path

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from kinopt.core.geometry.lattice import HARD_CELL_LIMIT
from kinopt.ocp.cache import DEFAULT_MAX_BYTES, DEFAULT_MAX_ENTRIES
from kinopt.planning.format import MAX_OBSTACLES
from kinopt.planning.resources import ResourceLimits

_LIMITS = ResourceLimits()  # the library's defaults are the server's


def _default_workers() -> int:
    return max(1, min(4, os.cpu_count() or 1))


def _default_db_path() -> Path:
    return Path(os.environ.get("XDG_DATA_HOME", Path.home() / ".local" / "share")) / "kinopt" / "jobs.db"


def _default_replica_id() -> str:
    import socket
    import uuid

    return f"{socket.gethostname()[:40]}-{os.getpid()}-{uuid.uuid4().hex[:6]}"


class Settings(BaseSettings):
    """Every field is read from ``KINOPT_<FIELD>`` (e.g. ``KINOPT_WORKERS=2``). Times in seconds."""

    model_config = SettingsConfigDict(env_prefix="KINOPT_")

    # --- execution ---------------------------------------------------------------------------------------
    workers: int = Field(default_factory=_default_workers, ge=1, le=64)
    """planning worker processes"""
    db_path: Path = Field(default_factory=_default_db_path)
    """SQLite file holding jobs, their events and results (when ``db_url`` is not set)"""
    db_url: str = Field(default="", pattern=r"^(|sqlite:///.*|postgres(ql)?://.*)$")
    """the job store: ``sqlite:///path/jobs.db`` (embedded, one server) or ``postgresql://user@host/db``
    (shared by several replicas); empty: SQLite at ``db_path``"""
    replica_lease_s: float = Field(default=10.0, ge=1.0, le=600.0)
    """shared store only: a replica that has not heartbeated for this long is taken for dead, and its running
    jobs are re-queued (or failed as ``interrupted``) by another; it heartbeats every quarter of it"""
    replica_id: str = Field(default_factory=_default_replica_id, pattern=r"^[A-Za-z0-9_.:-]{1,64}$")
    """shared store only: this replica's name in the store (the running jobs' ``owner``); unique per process
    (default: host name, process id and a random suffix)"""
    dispatch_poll_s: float = Field(default=0.2, gt=0, le=5.0)
    """shared store only: how often a replica with an idle worker looks for jobs submitted to another, and
    wakes its event streams (the other replicas' writes are not announced to it)"""
    executor: str = Field(default="local", pattern="^(local|ray)$")
    """where plans run: ``local`` (a pool of processes on this machine) or ``ray`` (planner actors on a Ray
    cluster, ``service.ray_executor``; ``pip install 'kinopt[ray]'``)"""
    ray_address: str = "auto"
    """the Ray cluster to join (``ray.init(address=...)``): ``auto`` (a cluster started on this machine),
    ``ray://host:10001`` or ``host:6379``; with ``executor=ray``, ``workers`` is the number of planner actors"""
    max_queue: int = Field(default=64, ge=0)
    """accepted-but-not-started plans (jobs and synchronous plans together); beyond it: 429"""
    max_attempts: int = Field(default=3, ge=1)
    """starts of a job before a crash fails it: a job found running at start-up (the server died) is failed as
    ``interrupted``, a job whose worker died as ``worker_crashed``, once it has been started this many times;
    before that it is queued again"""
    cancel_grace_s: float = Field(default=0.1, gt=0, le=5)
    """how long a cancelled planner may take to stop by itself before its worker process is killed"""
    replan_warm_up: bool = True
    """after a plan among moving obstacles, the worker builds its replans' NLP while idle (passed to the worker
    processes at start-up)"""

    # --- job store ---------------------------------------------------------------------------------------
    store_busy_timeout_s: float = Field(default=1.0, gt=0, le=30)
    """how long a store call waits for a lock another connection or process holds before the request is
    answered 503 ``store_unavailable`` (a write of this server takes milliseconds)"""
    job_retention_s: float = Field(default=30 * 86400.0, ge=0)
    """finished jobs older than this (since they finished) are deleted with their events, at start-up and
    every tenth of it (at most hourly); 0: kept until deleted"""
    legacy_delete_cancels: bool = True
    """``DELETE /v1/jobs/{id}`` on a queued or running job cancels it (deprecated, with a ``Deprecation``
    header); false: 409 ``job_not_finished`` (cancel with ``POST /v1/jobs/{id}/cancel``)"""

    # --- limits ------------------------------------------------------------------------------------------
    max_sync_budget_s: float = Field(default=30.0, gt=0)
    """cap on ``options.budget_s`` for ``POST /v1/plan``"""
    max_job_budget_s: float = Field(default=600.0, gt=0)
    """cap on ``options.budget_s`` for ``POST /v1/jobs``"""
    max_body_bytes: int = Field(default=1_048_576, ge=1024)
    """request bodies above this are refused with 413"""
    max_obstacles: int = Field(default=200, ge=0, le=MAX_OBSTACLES)
    """static obstacles a request may have (422 ``too_many_obstacles`` above): the request format caps them at
    ``MAX_OBSTACLES`` (its JSON Schema says so), a server may lower that"""
    max_ocp_intervals: int = Field(default=200, ge=4)
    """cap on ``options.ocp_intervals`` (422 ``ocp_resolution_too_large``) and on any OCP phase's intervals"""

    # --- resource limits (``kinopt.planning.resources.ResourceLimits``; above: 422 ``resource_limit``) -----
    max_room_side_m: float = Field(default=_LIMITS.max_room_side_m, gt=0)
    """longest side of the room [m]"""
    max_flight_s: float = Field(default=_LIMITS.max_flight_s, gt=0)
    """longest shortest-possible flight (straight line at the speed and acceleration bounds) [s]"""
    max_grid_cells: int = Field(default=_LIMITS.max_grid_cells, ge=1, le=HARD_CELL_LIMIT)
    """cells of any occupancy grid (lower bound, guide)"""
    max_nlp_bytes: int = Field(default=_LIMITS.max_nlp_bytes, ge=1)
    """estimated memory of the NLP every solve of a request must build [bytes]; at most ``nlp_cache_bytes``"""
    max_tree_nodes: int = Field(default=_LIMITS.max_tree_nodes, ge=1)
    """nodes of the seed planners' trees"""
    max_verify_samples: int = Field(default=_LIMITS.max_verify_samples, ge=1)
    """the verifier's fine samples for the shortest possible flight"""
    max_escape_samples: int = Field(default=_LIMITS.max_escape_samples, ge=1)
    """states the escape planner simulates at once"""
    max_clearance_terms: int = Field(default=_LIMITS.max_clearance_terms, ge=1)
    """point-obstacle pairs of one batched clearance check"""
    max_triangles: int = Field(default=_LIMITS.max_triangles, ge=1)
    """triangles of a scene's meshes (and of one uploaded asset)"""
    max_points: int = Field(default=_LIMITS.max_points, ge=1)
    """points of a scene's clouds and OctoMap leaves (and of one uploaded asset)"""
    assets_dir: Path | None = None
    """where uploaded assets are stored (default: ``assets`` beside ``db_path``)"""
    max_asset_bytes: int = Field(default=64 * 1_048_576, ge=1024)
    """an uploaded asset's largest size [bytes]; above: 413"""
    nlp_cache_entries: int = Field(default=DEFAULT_MAX_ENTRIES, ge=1)
    """built NLPs each worker process keeps (least recently used dropped first; passed to the workers)"""
    nlp_cache_bytes: int = Field(default=DEFAULT_MAX_BYTES, ge=1)
    """estimated memory each worker's NLP cache may hold [bytes]; no larger NLP is built"""
    max_batch_bytes: int = Field(default=64 * 1_048_576, ge=1024)
    """the JSON a ``POST /v1/batches`` sweep expands to: copies x (base request + the largest swept values)
    [bytes], checked before any copy is made (422 ``resource_limit`` naming ``sweep``); each copy costs about 15
    times its JSON in memory while it is checked and stored"""
    max_setpoints: int = Field(default=600_000, ge=1)
    """samples one ``GET /v1/jobs/{id}/setpoints`` may produce (duration x rate: 10 min at 1 kHz; above: 422
    ``resource_limit`` naming ``rate_hz``)"""
    sync_timeout_grace_s: float = Field(default=30.0, gt=0)
    """a synchronous plan that has not answered after budget + this is cancelled: 504"""

    # --- access ------------------------------------------------------------------------------------------
    api_keys: str = ""
    """comma-separated keys; when set, every route but /healthz needs ``Authorization: Bearer <key>`` or
    ``X-API-Key: <key>``"""
    cors_origins: str = ""
    """comma-separated origins allowed by CORS; empty: no CORS headers at all"""
    docs: bool = True
    """serve the interactive API docs at ``/docs`` (Swagger UI from the installed package, nothing fetched
    from the internet); false: 404"""

    # --- logging -----------------------------------------------------------------------------------------
    log_level: str = "INFO"
    log_format: str = Field(default="json", pattern="^(json|text)$")

    @model_validator(mode="after")
    def _nlp_fits_cache(self) -> Settings:
        if self.max_nlp_bytes > self.nlp_cache_bytes:
            raise ValueError("max_nlp_bytes must not exceed nlp_cache_bytes (no larger NLP is ever built)")
        return self

    def resource_limits(self) -> ResourceLimits:
        """The limits every plan of this server is checked against (``kinopt.planning.resources``)."""
        return ResourceLimits(
            max_room_side_m=self.max_room_side_m,
            max_flight_s=self.max_flight_s,
            max_grid_cells=self.max_grid_cells,
            max_ocp_intervals=self.max_ocp_intervals,
            max_nlp_bytes=self.max_nlp_bytes,
            max_tree_nodes=self.max_tree_nodes,
            max_verify_samples=self.max_verify_samples,
            max_escape_samples=self.max_escape_samples,
            max_clearance_terms=self.max_clearance_terms,
            max_triangles=self.max_triangles,
            max_points=self.max_points,
        )

    @property
    def store_url(self) -> str:
        """The job store's URL: ``db_url``, else SQLite at ``db_path``."""
        return self.db_url or f"sqlite:///{self.db_path}"

    @property
    def asset_directory(self) -> Path:
        return self.assets_dir if self.assets_dir is not None else self.db_path.parent / "assets"

    @property
    def api_key_list(self) -> list[str]:
        return [k.strip() for k in self.api_keys.split(",") if k.strip()]

    @property
    def cors_origin_list(self) -> list[str]:
        return [o.strip() for o in self.cors_origins.split(",") if o.strip()]
