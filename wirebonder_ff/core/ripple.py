"""
The period of the force-ripple bases, estimated from the data.

A motor constant that varies with the position, ``Kf (1 + a sin(2 pi p / P +
phase))``, needs the bases ``ripple_sin`` and ``ripple_cos`` of
:func:`~wirebonder_ff.core.bases.feedforward_basis` at its period P. When a
model's ``ripple_period`` is 0 the fit estimates P (:func:`search_period`): the
control-relevant cost of the model at the best theta (its nonlinearity fixed)
on a log-spaced grid of periods, then a bounded scalar minimisation between the
neighbours of the best grid point.
"""

import math

import numpy as np
from scipy.optimize import minimize_scalar

__all__ = ['PERIOD_RANGE', 'PERIOD_POINTS', 'search_period']

#: Searched ripple periods relative to the travel of the training reference [-].
PERIOD_RANGE = (0.4, 12.0)

#: Number of log-spaced periods of the grid.
PERIOD_POINTS = 40


def search_period(cost_at, travel, period_range=PERIOD_RANGE, points=PERIOD_POINTS):
    """
    Estimate the ripple period by a grid and a bounded scalar refinement.

    Parameters
    ----------
    cost_at : callable
        ``cost_at(period) -> float``: the model's cost with the ripple bases at
        that period [m] (any scale; only its minimum matters).
    travel : float
        Range ``max r - min r`` of the training reference [m], > 0.
    period_range : tuple of float
        Searched periods relative to ``travel``.
    points : int
        Grid points, >= 3.

    Returns
    -------
    period : float
        The estimated period [m].
    grid : dict
        ``period`` and ``cost`` of the grid (lists).

    """
    if not (math.isfinite(travel) and travel > 0.0):
        raise ValueError(f'the reference must move to estimate a ripple period (travel '
                         f'{travel!r} m)')
    if int(points) < 3:
        raise ValueError('points must be >= 3')
    periods = travel * np.geomspace(period_range[0], period_range[1], int(points))
    costs = np.array([cost_at(p) for p in periods])
    k = int(np.argmin(costs))
    lo, hi = periods[max(k - 1, 0)], periods[min(k + 1, len(periods) - 1)]
    best = (float(costs[k]), float(periods[k]))
    if hi > lo:
        sol = minimize_scalar(lambda u: cost_at(math.exp(u)), method='bounded',
                              bounds=(math.log(lo), math.log(hi)),
                              options={'xatol': 1e-4})
        if sol.success and sol.fun < best[0]:
            best = (float(sol.fun), float(math.exp(sol.x)))
    return best[1], {'period': periods.tolist(), 'cost': costs.tolist()}
