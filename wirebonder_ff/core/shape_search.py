"""
The scalar shape parameters of the bases, estimated from the data.

Two bases of :func:`~wirebonder_ff.core.bases.feedforward_basis` have a scale
that is not a gain: the period P of ``ripple_sin`` / ``ripple_cos`` (a motor
constant ``Kf (1 + a sin(2 pi p / P + phase))``) and the smoothing velocity v_s
of ``coulomb`` (``tanh(v / v_s)``; a v_s five times the machine's leaves 60 x
the noise floor on a noise-free 5 % friction). When a model's value is 0 the fit
estimates it (:func:`search_scalar`): the control-relevant cost of the model at
the best theta (its nonlinearity fixed) on a log-spaced grid, then a bounded
scalar minimisation between the neighbours of the best grid point.
:data:`SHAPE_RANGES` gives the grids.
"""

import math

import numpy as np
from scipy.optimize import minimize_scalar

__all__ = ['SHAPE_RANGES', 'POINTS', 'search_scalar']

#: Searched values relative to their scale: the ripple period over the travel of the
#: training reference, the Coulomb smoothing velocity over its peak speed [-].
SHAPE_RANGES = {'ripple_period': (0.4, 12.0), 'coulomb_velocity': (1e-4, 0.1)}

#: Number of log-spaced values of the grid.
POINTS = 40


def search_scalar(cost_at, scale, value_range, points=POINTS, xatol=1e-4):
    """
    Estimate a positive scalar by a log-spaced grid and a bounded scalar refinement.

    Parameters
    ----------
    cost_at : callable
        ``cost_at(value) -> float``: the model's cost at that value (any
        scale; only its minimum matters).
    scale : float
        The value's scale (travel [m], peak speed [m/s]), > 0.
    value_range : tuple of float
        Searched values relative to ``scale``.
    points : int
        Grid points, >= 3.
    xatol : float
        Tolerance of the refinement in ``log(value)``.

    Returns
    -------
    value : float
        The estimate.
    grid : dict
        ``value`` and ``cost`` of the grid (lists).

    """
    if not (math.isfinite(scale) and scale > 0.0):
        raise ValueError(f'the reference must move to estimate a basis scale (scale '
                         f'{scale!r})')
    if int(points) < 3:
        raise ValueError('points must be >= 3')
    periods = scale * np.geomspace(value_range[0], value_range[1], int(points))
    costs = np.array([cost_at(p) for p in periods])
    k = int(np.argmin(costs))
    lo, hi = periods[max(k - 1, 0)], periods[min(k + 1, len(periods) - 1)]
    best = (float(costs[k]), float(periods[k]))
    if hi > lo:
        sol = minimize_scalar(lambda u: cost_at(math.exp(u)), method='bounded',
                              bounds=(math.log(lo), math.log(hi)),
                              options={'xatol': xatol})
        if sol.success and sol.fun < best[0]:
            best = (float(sol.fun), float(math.exp(sol.x)))
    return best[1], {'value': periods.tolist(), 'cost': costs.tolist()}
