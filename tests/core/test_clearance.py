import numpy as np

from kinopt.core.geometry.clearance import BatchedClearance
from kinopt.core.problem import PlanningProblem
from kinopt.core.vehicle import Body, Vehicle
from tests.conftest import cluttered_problem


def test_batched_clearance_equals_the_scene_and_body_clearance(rng):
    pb = cluttered_problem()
    bc = BatchedClearance(pb.scene)
    pts = rng.uniform([-0.5, -0.5, -0.5], [8.5, 5.5, 3.5], size=(40, 25, 3))
    np.testing.assert_allclose(bc(pts), pb.scene.clearance(pts), rtol=0, atol=1e-12)
    body = Body(offsets=((0.3, 0.0, 0.0), (-0.2, 0.1, 0.05)), radii=(0.1, 0.15))
    pb2 = PlanningProblem(pb.scene, pb.start, pb.goal, Vehicle(body=body))
    states = np.concatenate([pts[..., :3], rng.uniform(-1, 1, size=(40, 25, 3))], axis=-1)
    np.testing.assert_allclose(bc.body_clearance(pb2, states), pb2.body_clearance(states), rtol=0, atol=1e-12)
