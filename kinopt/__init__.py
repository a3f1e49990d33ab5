"""kinopt: minimum-time, verified kinodynamic trajectories for a drone in a known indoor lab."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("kinopt")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0+unknown"
