"""Service settings from ``KINOPT_*`` environment variables."""

from __future__ import annotations

import os

from pydantic_settings import BaseSettings, SettingsConfigDict


def _default_workers() -> int:
    return max(1, min(4, os.cpu_count() or 1))


class Settings(BaseSettings):
    """KINOPT_WORKERS: planning worker processes; KINOPT_MAX_SYNC_BUDGET_S: cap on ``options.budget_s`` for
    ``POST /v1/plan`` [s]; KINOPT_LOG_LEVEL: logging level."""

    model_config = SettingsConfigDict(env_prefix="KINOPT_")

    workers: int = _default_workers()
    max_sync_budget_s: float = 30.0
    log_level: str = "INFO"
