"""
Output nonlinearities h of the Wiener feedforward ``f = h(Psi(r) theta)``.

Each ``h`` models the inverse of the actuator's input nonlinearity g
(current saturation) and maps the force-producing current x [A] to the
commanded current u [A]. All share one interface, used by the fit, ILC-BF and
the controller alike:

- ``h(x, margin)`` -> ``(f, clipped)``: evaluation with the domain guarded
  (``x`` clipped to the guarded domain, the clipped samples counted);
- ``derivatives(x, margin)`` -> ``(h, dh/dx, dh/dp, clipped)``, with ``p`` the
  fit coordinates of :attr:`vector` (smooth, bounded by :attr:`bounds`);
- ``with_vector(p)`` -> a new instance; ``parameters()`` and
  ``from_parameters(dict)`` the persistent form: a dict of floats and lists of
  floats (ROS double and double-array parameters).

Classes:

- :class:`Identity` (``identity``): ``h(x) = x``, the linear feedforward.
- :class:`Atanh` (``atanh``, paper eq. 14): ``h = phi atanh(x / phi)``, the
  inverse of ``g(u) = phi tanh(u / phi)``; fit coordinate ``mu = 1 / phi^2``.
- :class:`Algebraic` (``algebraic``): ``h = x / sqrt(1 - (x / phi)^2)``, the
  inverse of the algebraic sigmoid ``g(u) = u / sqrt(1 + (u / phi)^2)``; fit
  coordinate ``mu = 1 / phi^2``. Both have ``h'(0) = 1`` and their linear limit
  at ``mu = 0``, where the cost stays smooth.
- :class:`Monotone` (``monotone``): a learned strictly increasing odd inverse
  ``h(x) = sign(x) int_0^|x| s(t) dt`` whose slope s is piecewise linear
  through ``s(0) = 1`` and ``s(x_i) = exp(q_i)`` at knots ``0 < x_1 < ... <
  x_K`` [A], constant beyond the last knot. ``s > 0`` everywhere, so h is
  strictly increasing and invertible; ``s(0) = 1`` keeps theta's meaning (the
  small-signal gain). Fit coordinates: the log-slopes ``q``. Its domain guard
  is ``|x| <= MONOTONE_LIMIT * x_K``: beyond twice the span of the data the
  learned curve is a guess.
"""

import math

import numpy as np

from .wiener import _h_mu, DOMAIN_MARGIN, wiener_nonlinearity

__all__ = ['NONLINEARITIES', 'MONOTONE_LIMIT', 'LOG_SLOPE_BOUND', 'Nonlinearity', 'Identity',
           'Atanh', 'Algebraic', 'Monotone', 'make_nonlinearity']

#: Names accepted by :func:`make_nonlinearity`.
NONLINEARITIES = ('identity', 'atanh', 'algebraic', 'monotone')
#: Domain guard of :class:`Monotone`, relative to its last knot.
MONOTONE_LIMIT = 2.0
#: Bound on the log-slopes of :class:`Monotone` in the fit (slopes in [e^-4, e^4]).
LOG_SLOPE_BOUND = 4.0


def _phi_from(params, name):
    phi = params.get('phi')
    phi = math.inf if phi is None else float(phi)
    if not (phi > 0.0) or math.isnan(phi):
        raise ValueError(f'{name} phi = {phi!r} must be > 0 (inf or None: linear)')
    return phi


class Nonlinearity:
    """
    Base class: the interface every h implements (see the module docstring).

    Attributes
    ----------
    name : str
        One of :data:`NONLINEARITIES`.

    """

    name = ''

    @property
    def vector(self):
        """Fit coordinates p, shape ``(n,)``."""
        return np.zeros(0)

    @property
    def bounds(self):
        """Lower and upper bounds of p for the fit."""
        return np.zeros(0), np.zeros(0)

    @property
    def n_parameters(self):
        """Count the fitted parameters of h."""
        return self.vector.size

    def with_vector(self, p):
        """Return a copy with fit coordinates p."""
        return self

    def parameters(self):
        """Return the persistent form: a dict of floats / lists of floats."""
        return {}

    @classmethod
    def from_parameters(cls, params):
        """Rebuild from :meth:`parameters` output."""
        return cls()

    def __call__(self, x, margin=DOMAIN_MARGIN):
        """
        Evaluate the guarded ``h(x)``.

        Parameters
        ----------
        x : numpy.ndarray
            Linear feedforward ``Psi(r) theta`` [A].
        margin : float
            Relative margin of the domain guard.

        Returns
        -------
        f : numpy.ndarray
            Feedforward [A], finite for finite x.
        clipped : int
            Samples outside the guarded domain.

        """
        h, _, _, clipped = self.derivatives(x, margin)
        return h, clipped

    def derivatives(self, x, margin=DOMAIN_MARGIN):
        """
        Evaluate h and its derivatives.

        Returns
        -------
        h : numpy.ndarray
            Shape ``(N,)``.
        dh_dx : numpy.ndarray
            Shape ``(N,)``; 0 where clipped.
        dh_dp : numpy.ndarray
            Shape ``(n, N)``, with respect to :attr:`vector`.
        clipped : int
            Samples outside the guarded domain.

        """
        x = np.asarray(x, dtype=float)
        return x.copy(), np.ones_like(x), np.zeros((0, x.size)), 0

    def natural_std(self, cov):
        """
        Return the std of the persistent parameters from the covariance of p.

        Parameters
        ----------
        cov : numpy.ndarray
            Covariance of p, shape ``(n, n)``.

        Returns
        -------
        dict
            Name -> float or list of float.

        """
        return {}

    def __repr__(self):
        """Name and persistent parameters."""
        return f'{type(self).__name__}({self.parameters()})'


class Identity(Nonlinearity):
    """``h(x) = x``: the linear feedforward (no parameters)."""

    name = 'identity'


class _MuFamily(Nonlinearity):
    """A one-parameter saturation inverse in ``mu = 1 / phi^2``, linear at mu = 0."""

    def __init__(self, phi=math.inf):
        self.phi = _phi_from({'phi': phi}, self.name)

    @property
    def mu(self):
        """``1 / phi^2`` [1/A^2]."""
        return 0.0 if math.isinf(self.phi) else 1.0 / (self.phi * self.phi)  # no overflow

    @property
    def vector(self):
        """``[mu]``."""
        return np.array([self.mu])

    @property
    def bounds(self):
        """``mu >= 0``; the upper bound is set by the fit from the data."""
        return np.array([0.0]), np.array([np.inf])

    def with_vector(self, p):
        """Return a copy with ``mu = p[0]`` (``mu <= 0``: the linear limit)."""
        mu = float(p[0])
        return type(self)(1.0 / math.sqrt(mu) if mu > 0.0 else math.inf)

    def parameters(self):
        """``{'phi': phi}`` [A]; ``None`` for the linear limit."""
        return {'phi': float(self.phi) if math.isfinite(self.phi) else None}

    @classmethod
    def from_parameters(cls, params):
        """Rebuild from ``{'phi': ...}``."""
        return cls(_phi_from(params, cls.name))

    def natural_std(self, cov):
        """``std(phi) = std(mu) / (2 mu^1.5)``; omitted at the linear limit."""
        mu = self.mu
        if mu <= 0.0 or not np.isfinite(cov[0, 0]):
            return {}
        try:
            return {'phi': math.sqrt(max(cov[0, 0], 0.0)) * 0.5 * mu ** -1.5}
        except OverflowError:  # mu at the linear limit in all but name
            return {'phi': math.inf}


class Atanh(_MuFamily):
    """
    ``h(x) = phi atanh(x / phi)`` (paper eq. 14), guarded at ``|x| <= (1 - margin) phi``.

    Parameters
    ----------
    phi : float
        Saturation parameter [A], > 0; ``inf`` is the identity.

    """

    name = 'atanh'

    def __call__(self, x, margin=DOMAIN_MARGIN):
        """Evaluate with :func:`~wirebonder_ff.core.wiener.wiener_nonlinearity` (identical)."""
        return wiener_nonlinearity(x, self.phi, margin)

    def derivatives(self, x, margin=DOMAIN_MARGIN):
        """h, dh/dx, dh/dmu (as in the paper's fit), clipped count."""
        x = np.asarray(x, dtype=float)
        h, dh_dx, dh_dmu, clipped = _h_mu(x, self.mu, margin)
        return h, dh_dx, dh_dmu[None, :], clipped


class Algebraic(_MuFamily):
    """
    ``h(x) = x / sqrt(1 - (x / phi)^2)``, guarded at ``|x| <= (1 - margin) phi``.

    The inverse of the algebraic sigmoid ``g(u) = u / sqrt(1 + (u / phi)^2)``,
    which saturates more gently than tanh (``g -> phi`` as ``1 - O(1/u^2)``
    instead of exponentially).

    Parameters
    ----------
    phi : float
        Saturation parameter [A], > 0; ``inf`` is the identity.

    """

    name = 'algebraic'

    def derivatives(self, x, margin=DOMAIN_MARGIN):
        """h, dh/dx, dh/dmu, clipped count; smooth in mu down to mu = 0."""
        x = np.asarray(x, dtype=float)
        mu = self.mu
        if mu <= 0.0:
            return x.copy(), np.ones_like(x), (0.5 * x ** 3)[None, :], 0
        kappa = math.sqrt(mu)
        bound = (1.0 - margin) / kappa
        out = ~(np.abs(x) <= bound)
        clipped = int(np.count_nonzero(out))
        xc = np.clip(x, -bound, bound) if clipped else x
        q = 1.0 - mu * xc * xc
        root = np.sqrt(q)
        h = xc / root
        dh_dx = 1.0 / (q * root)
        dh_dmu = 0.5 * xc ** 3 * dh_dx
        if clipped:  # h = xc(mu) / sqrt(1 - (1 - margin)^2) with xc = (1 - margin) / kappa
            dh_dx[out] = 0.0
            dh_dmu[out] = -0.5 * h[out] / mu
        return h, dh_dx, dh_dmu[None, :], clipped


class Monotone(Nonlinearity):
    """
    Learned strictly increasing odd inverse through a few knots.

    Parameters
    ----------
    knots : array_like
        ``x_1 < ... < x_K`` [A], all > 0.
    log_slopes : array_like, optional
        ``q_i = log s(x_i)`` [-], one per knot; default 0 (the identity).

    """

    name = 'monotone'

    def __init__(self, knots, log_slopes=None):
        knots = np.asarray(knots, dtype=float).reshape(-1)
        if knots.size < 1 or not np.all(np.isfinite(knots)) or knots[0] <= 0.0 \
                or np.any(np.diff(knots) <= 0.0):
            raise ValueError(f'monotone knots {knots.tolist()} must be finite, > 0 and '
                             'strictly increasing')
        q = np.zeros(knots.size) if log_slopes is None else \
            np.asarray(log_slopes, dtype=float).reshape(-1)
        if q.shape != knots.shape or not np.all(np.isfinite(q)):
            raise ValueError(f'monotone log_slopes {q.tolist()} must be finite, one per knot')
        self.knots = knots
        self.log_slopes = q
        self._x = np.concatenate([[0.0], knots])                  # x_0 .. x_K
        self._dx = np.diff(self._x)
        k = knots.size
        # cum[i, m] = int_0^{x_i} B_m(t) dt for the hat functions B_0 .. B_K.
        self._cum = np.zeros((k + 1, k + 1))
        for i in range(1, k + 1):
            self._cum[i] = self._cum[i - 1]
            self._cum[i, i - 1] += 0.5 * self._dx[i - 1]
            self._cum[i, i] += 0.5 * self._dx[i - 1]

    @classmethod
    def spanning(cls, peak, count=4, log_slopes=None):
        """
        Knots equally spaced over ``(0, peak]``.

        Parameters
        ----------
        peak : float
            Largest ``|x|`` of the data [A], > 0.
        count : int
            Number of knots, >= 1.
        log_slopes : array_like, optional
            Initial log-slopes.

        """
        if not (math.isfinite(peak) and peak > 0.0) or int(count) < 1:
            raise ValueError(f'monotone knots need peak > 0 ({peak!r}) and count >= 1')
        return cls(peak * np.arange(1, int(count) + 1) / int(count), log_slopes)

    @property
    def slopes(self):
        """``s(x_0 = 0) = 1, s(x_1), ..., s(x_K)``."""
        return np.concatenate([[1.0], np.exp(self.log_slopes)])

    @property
    def limit(self):
        """Domain guard ``MONOTONE_LIMIT * x_K`` [A]."""
        return MONOTONE_LIMIT * float(self.knots[-1])

    @property
    def vector(self):
        """Return the log-slopes q (the fit coordinates)."""
        return self.log_slopes.copy()

    @property
    def bounds(self):
        """``|q| <= LOG_SLOPE_BOUND``."""
        b = np.full(self.knots.size, LOG_SLOPE_BOUND)
        return -b, b

    def with_vector(self, p):
        """Return a copy with log-slopes p."""
        return Monotone(self.knots, p)

    def parameters(self):
        """``{'knots': [...], 'log_slopes': [...]}``."""
        return {'knots': [float(v) for v in self.knots],
                'log_slopes': [float(v) for v in self.log_slopes]}

    @classmethod
    def from_parameters(cls, params):
        """Rebuild from ``{'knots': ..., 'log_slopes': ...}``."""
        try:
            return cls(params['knots'], params.get('log_slopes'))
        except KeyError:
            raise ValueError('monotone parameters need knots') from None

    def natural_std(self, cov):
        """``{'log_slopes': [...]}``."""
        return {'log_slopes': [math.sqrt(max(v, 0.0)) for v in np.diag(cov)]}

    def derivatives(self, x, margin=DOMAIN_MARGIN):
        """h, dh/dx = s(|x|), dh/dq, clipped count (``|x| > limit``)."""
        x = np.asarray(x, dtype=float)
        sign = np.sign(x)
        t = np.abs(x)
        out = ~(t <= self.limit)
        clipped = int(np.count_nonzero(out))
        if clipped:
            t = np.where(out, self.limit, t)
        k = self.knots.size
        s = self.slopes
        seg = np.minimum(np.searchsorted(self._x, t, side='right') - 1, k)  # 0 .. K
        tau = t - self._x[seg]
        inside = seg < k
        dx = np.where(inside, self._dx[np.minimum(seg, k - 1)], 1.0)
        frac = np.where(inside, tau / dx, 0.0)
        # int_0^t B_m: cumulated full segments plus the current one.
        ib = self._cum[seg].T.copy()                                 # (K + 1, N)
        cols = np.arange(t.size)
        ib[seg, cols] += np.where(inside, tau - 0.5 * tau * frac, tau)
        nxt = np.minimum(seg + 1, k)
        ib[nxt, cols] += np.where(inside, 0.5 * tau * frac, 0.0)
        h = sign * (s @ ib)
        slope = np.where(inside, s[seg] + (s[nxt] - s[seg]) * frac, s[k])
        dh_dq = sign * ib[1:] * s[1:, None]
        if clipped:
            slope[out] = 0.0
        return h, slope, dh_dq, clipped


_CLASSES = {'identity': Identity, 'atanh': Atanh, 'algebraic': Algebraic,
            'monotone': Monotone}


def make_nonlinearity(name, parameters=None):
    """
    Build a nonlinearity from its name and persistent parameters.

    Parameters
    ----------
    name : str
        One of :data:`NONLINEARITIES`.
    parameters : dict, optional
        ``{'phi': float}`` (atanh, algebraic; absent or None: the linear limit),
        ``{'knots': [...], 'log_slopes': [...]}`` (monotone, required).

    Returns
    -------
    Nonlinearity

    """
    if name not in _CLASSES:
        raise ValueError(f'feedforward.nonlinearity = {name!r} must be one of '
                         f'{", ".join(NONLINEARITIES)}')
    return _CLASSES[name].from_parameters(dict(parameters or {}))
