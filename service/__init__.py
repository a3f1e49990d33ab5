"""kinopt service: FastAPI routers, tasks, jobs and storage, executors, settings, SDK, CLI and viewer (imports
``kinopt.planning``, ``kinopt.ocp`` and ``kinopt.core``)."""
