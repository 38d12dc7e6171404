"""The apparatus and its specimen: what a simple shear test is built of.

Holds the placement of balls (lattice, radius expansion scales), the caps' grips,
the specimen (mould, rings, caps and their model) or a periodic cell of the same grading
(cell), built from a Config into a solver Simulation. May import ``tdem.config`` and ``tdem.solver``.
"""
