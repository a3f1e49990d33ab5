"""kinopt core: vehicle model, scene and collision, grid search, sampling planners, verification.

Nothing here imports casadi or fastapi; the OCP layer (``ocp``) and the service (``service``) build on it.
"""
