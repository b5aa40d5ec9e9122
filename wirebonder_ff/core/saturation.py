"""
Static current-saturation curves of the simulated motor.

The Hammerstein plant maps the commanded current u [A] to the force-producing
current x = g(u) [A] (the current that, times the nominal motor constant Kf,
gives the force). Three shapes, chosen by ``saturation.shape``:

``tanh``
    ``g(u) = i_max tanh(u / i_max)`` (paper eq. 13, the learner's model class).
``algebraic``
    ``g(u) = u / sqrt(1 + (u / i_max)^2)``: the same slope 1 at the origin and the
    same asymptote ``i_max``, but a slower (algebraic, ``1 - i_max^2 / (2 u^2)``)
    approach to it, so it is outside the tanh class.
``table``
    A measured, strictly increasing curve ``(table_current, table_force)``
    interpolated monotonically (piecewise cubic Hermite, ``scipy.interpolate.
    PchipInterpolator``: no overshoot between knots, exact at them). A table that
    starts at ``(0, 0)`` is one-sided and extended to negative currents by odd
    symmetry, ``g(-u) = -g(u)``; a table whose currents span zero
    (``table_current[0] < 0 < table_current[-1]``) is used as it is. Beyond the
    last (and first) knot the curve continues as a straight line with the
    interpolant's slope at that knot, so it stays continuous, once
    differentiable and monotone (flat when that end slope is 0).
"""

import math

import numpy as np
from scipy.interpolate import PchipInterpolator

__all__ = ['SATURATION_SHAPES', 'check_table', 'Saturation']

#: Values of ``saturation.shape``.
SATURATION_SHAPES = ('tanh', 'algebraic', 'table')


def check_table(current, force):
    """
    Validate a measured saturation curve.

    Parameters
    ----------
    current : sequence of float
        Commanded currents of the knots [A].
    force : sequence of float
        Equivalent linear (force-producing) currents at the knots [A].

    Returns
    -------
    tuple of tuple of float
        ``(current, force)`` as tuples of floats.

    Raises
    ------
    ValueError
        Naming ``saturation.table_current`` or ``saturation.table_force``: fewer
        than 2 knots, different lengths, a non-finite value, not strictly
        increasing, or a table that neither starts at (0, 0) nor spans zero.

    """
    c = tuple(float(v) for v in current)
    f = tuple(float(v) for v in force)
    if len(c) < 2:
        raise ValueError(f'saturation.table_current has {len(c)} knots, at least 2 needed')
    if len(f) != len(c):
        raise ValueError(f'saturation.table_force has {len(f)} values, '
                         f'saturation.table_current {len(c)}: they must be equally long')
    for name, values in (('saturation.table_current', c), ('saturation.table_force', f)):
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f'{name} = {list(values)!r} must be finite')
        if not all(b > a for a, b in zip(values, values[1:])):
            raise ValueError(f'{name} = {list(values)!r} must be strictly increasing')
    if not (c[0] == 0.0 and f[0] == 0.0) and not (c[0] < 0.0 < c[-1]):
        raise ValueError(
            f'saturation.table_current = {list(c)!r}: a table must either start at '
            '(0 A, 0 A) (one-sided, extended by odd symmetry) or span zero current')
    return c, f


class Saturation:
    """
    One saturation curve ``x = g(u)``, scalar (servo loop) and vectorised.

    Parameters
    ----------
    shape : str
        ``tanh``, ``algebraic`` or ``table``.
    i_max : float
        Saturation parameter [A] of ``tanh`` and ``algebraic`` (``inf``: identity).
    table_current, table_force : sequence of float
        The measured curve of ``table`` (see :func:`check_table`).

    """

    def __init__(self, shape='tanh', i_max=math.inf, table_current=(), table_force=()):
        if shape not in SATURATION_SHAPES:
            raise ValueError(f'saturation.shape = {shape!r}: allowed values are '
                             f'{", ".join(SATURATION_SHAPES)}')
        self.shape = shape
        self.i_max = float(i_max)
        self._odd = False
        if shape == 'table':
            c, f = check_table(table_current, table_force)
            self._odd = c[0] == 0.0
            self._pchip = PchipInterpolator(np.array(c), np.array(f), extrapolate=False)
            slopes = self._pchip.derivative()(np.array([c[0], c[-1]]))
            self._ends = (c[0], f[0], float(slopes[0]), c[-1], f[-1], float(slopes[1]))
            # Knots and per-interval cubic coefficients as floats for the scalar path.
            self._knots = c
            self._coef = tuple(tuple(float(v) for v in self._pchip.c[:, j])
                               for j in range(len(c) - 1))

    def __call__(self, u):
        """Return g(u) [A] for a float or an array of commanded currents [A]."""
        if np.ndim(u) == 0:
            return self.scalar(float(u))
        u = np.asarray(u, dtype=float)
        if self.shape == 'tanh':
            return u if math.isinf(self.i_max) else self.i_max * np.tanh(u / self.i_max)
        if self.shape == 'algebraic':
            return u if math.isinf(self.i_max) else u / np.sqrt(1.0 + (u / self.i_max) ** 2)
        if self._odd:
            return np.sign(u) * self._table(np.abs(u))
        return self._table(u)

    def _table(self, u):
        c0, f0, s0, c1, f1, s1 = self._ends
        inside = self._pchip(np.clip(u, c0, c1))
        below = np.where(u < c0, f0 + s0 * (u - c0), inside)
        return np.where(u > c1, f1 + s1 * (u - c1), below)

    def scalar(self, u):
        """Return g(u) [A] of one float without allocating (the servo-loop path)."""
        if self.shape == 'tanh':
            return u if math.isinf(self.i_max) else self.i_max * math.tanh(u / self.i_max)
        if self.shape == 'algebraic':
            if math.isinf(self.i_max):
                return u
            q = u / self.i_max
            return u / math.sqrt(1.0 + q * q)
        if self._odd and u < 0.0:
            return -self._table_scalar(-u)
        return self._table_scalar(u)

    def _table_scalar(self, u):
        c0, f0, s0, c1, f1, s1 = self._ends
        if u >= c1:
            return f1 + s1 * (u - c1)
        if u <= c0:
            return f0 + s0 * (u - c0)
        knots = self._knots
        lo, hi = 0, len(knots) - 1
        while hi - lo > 1:  # bisection: knots[lo] <= u < knots[hi]
            mid = (lo + hi) // 2
            if knots[mid] <= u:
                lo = mid
            else:
                hi = mid
        a3, a2, a1, a0 = self._coef[lo]
        t = u - knots[lo]
        return ((a3 * t + a2) * t + a1) * t + a0

    def slope_at_zero(self):
        """Return g'(0) [-], the small-signal gain of the curve."""
        if self.shape != 'table':
            return 1.0
        return float(self._pchip.derivative()(0.0))
