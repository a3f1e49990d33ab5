"""The routes' dependencies: the app's settings, metrics and job manager, typed (``Annotated[..., Depends]``).

The only module that reads ``request.app.state``: ``create_app`` puts the settings and metrics there, its
lifespan the job manager (it exists only while the app runs).
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from kinopt.service.jobs import JobManager
from kinopt.service.metrics import Metrics
from kinopt.service.settings import Settings


def get_settings(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


def get_metrics(request: Request) -> Metrics:
    metrics: Metrics = request.app.state.metrics
    return metrics


def get_manager(request: Request) -> JobManager:
    manager: JobManager = request.app.state.manager
    return manager


SettingsDep = Annotated[Settings, Depends(get_settings)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]
ManagerDep = Annotated[JobManager, Depends(get_manager)]
