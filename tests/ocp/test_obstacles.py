import casadi as ca
import numpy as np

from kinopt.core.geometry.scene import Box, Cylinder, Room, Scene, Sphere
from kinopt.ocp.obstacles import clearance_constraints, obstacle_counts, obstacle_parameters


def test_smooth_constraints_are_conservative(rng):
    """Wherever the smooth constraint holds, the exact clearance is at least the required distance."""
    obstacles = (
        Sphere((0.0, 0.0, 0.0), 0.5),
        Box((0.0, 0.0, 0.0), (1.0, 0.6, 0.8), (0.2, 0.3, 0.9)),
        Cylinder((0.0, 0.0), 0.4, -0.5, 0.5),
    )
    required = 0.25
    for ob in obstacles:
        ordered = (
            *(o for o in (ob,) if isinstance(o, Sphere)),
            *(o for o in (ob,) if isinstance(o, Box)),
            *(o for o in (ob,) if isinstance(o, Cylinder)),
        )
        scene = Scene(Room((-5, -5, -5), (5, 5, 5)), ordered)
        p = ca.SX.sym("p", 3)
        g = clearance_constraints(p, obstacle_parameters(scene), obstacle_counts(scene), required)
        fn = ca.Function("g", [p], [g[0]])
        pts = rng.uniform(-1.5, 1.5, size=(3000, 3))
        vals = np.array([float(fn(q)) for q in pts])
        exact = ob.signed_distance(pts)
        assert np.all(exact[vals >= 0] >= required - 1e-9)
        # Not too conservative either: points well clear satisfy it.
        assert np.all(vals[exact >= required + 0.05] >= 0)
