"""kinopt service: FastAPI app, schemas, worker pool, settings, CLI and plots (imports core and ocp)."""

__version__ = "0.1.0"
