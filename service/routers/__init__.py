"""The HTTP routes, one router per resource: ``meta`` (health, version, metrics), ``plan`` (synchronous plans),
``jobs`` (asynchronous jobs, their events and viewer), ``plans`` (replans and strikes of stored plans)."""
