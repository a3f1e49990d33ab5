"""kinopt planning layer: the pipeline as stages (lower bound, escape, OCP starts, seed, contingency), replanning on
the fly and the closed-loop simulation, and the plan options. Imports ``kinopt.core`` and ``kinopt.ocp``; never
``kinopt.service``. Kept light: importing the package loads nothing heavy."""
