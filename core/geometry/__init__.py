"""Geometry of the world: the scene (room, static and moving obstacles, rope plane) with exact vectorised signed
distances, the batched body clearance, the FCL collision world, and the occupancy grid with its lower bound."""
