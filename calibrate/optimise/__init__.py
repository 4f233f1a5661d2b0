"""Optimisation on the surrogate models: single point, Pareto fronts, weighted cycle.

:func:`optimise_point` (multi-start SLSQP with a differential-evolution fallback),
:func:`pareto_front` (epsilon-constraint sweep), :func:`optimise_cycle` (weighted sum over
operating points with budgets and a smoothness penalty, solved jointly).
"""

from calibrate.optimise.cycle import CycleProblem, CycleResult, neighbour_pairs, optimise_cycle
from calibrate.optimise.pareto import pareto_front
from calibrate.optimise.point import Linear, PointProblem, PointResult, optimise_point

__all__ = [
    "CycleProblem",
    "CycleResult",
    "Linear",
    "PointProblem",
    "PointResult",
    "neighbour_pairs",
    "optimise_cycle",
    "optimise_point",
    "pareto_front",
]
