"""The sampling planners: kinodynamic trees (RRT, BiRRT, EST) on one tree base, their steering, nearest
neighbours and grid guide, the options they share, and the safe-mode escape planner."""
