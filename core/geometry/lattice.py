"""The shape of a voxel lattice over a room, computed without building it.

One definition serves the occupancy grid (``core.geometry.grid.OccupancyGrid``) and the resource model that
bounds its size before any grid is built (``planning.resources``). NumPy-free on purpose: the request format
imports the resource model.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

MIN_AUTO_RESOLUTION_M = 0.05  # finest step an automatic resolution chooses [m]
LOWER_BOUND_CELLS = 60_000  # cells the lower bound's grid aims at (its resolution follows the room's volume)
# Most cells any grid is built with, whatever the limits say: at about 650 bytes per cell at the peak of a guide
# build (measured), 8 million cells need some 5 GB, more than the machines this runs on can spare per process.
HARD_CELL_LIMIT = 8_000_000


def auto_resolution(size: Sequence[float], max_cells: int) -> float:
    """The step [m] that puts about ``max_cells`` cells in a room of ``size`` (3,) [m], never finer than
    ``MIN_AUTO_RESOLUTION_M``. Non-finite for a non-finite or overflowing room volume."""
    volume = math.prod(float(s) for s in size)
    return max(MIN_AUTO_RESOLUTION_M, (volume / max_cells) ** (1 / 3))


def lattice_shape(size: Sequence[float], resolution_m: float) -> tuple[int, int, int]:
    """Cells per axis of a lattice with step ``resolution_m`` over ``size`` (3,) [m]: at least one per axis (a
    room thinner than a cell still gets a layer). Raises ``ValueError`` for a non-finite or non-positive size
    or step (``int`` of NaN or infinity would raise deep inside NumPy, or worse)."""
    if not (math.isfinite(resolution_m) and resolution_m > 0):
        raise ValueError(f"the grid step must be finite and positive, not {resolution_m}")
    if not all(math.isfinite(s) and s > 0 for s in size):
        raise ValueError(f"the room's size must be finite and positive, not {tuple(size)}")
    ratios = [float(s) / resolution_m for s in size]
    if not all(math.isfinite(r) for r in ratios):
        raise ValueError(f"a {resolution_m} m step over {tuple(size)} m overflows")
    nx, ny, nz = (max(1, math.floor(r)) for r in ratios)
    return nx, ny, nz


def lattice_cells(size: Sequence[float], resolution_m: float) -> int:
    """Cells of :func:`lattice_shape` (a Python int: no overflow however large)."""
    return math.prod(lattice_shape(size, resolution_m))
