"""
Wiener feedforward and its control-relevant fit (paper eq. 10-14).

The feedforward operator ``F(theta) r`` (eq. 12) and its bases are in
:mod:`wirebonder_ff.core.bases`.

Wiener feedforward (eq. 14): ``f = h(F(theta) r, phi) = phi * atanh(F r / phi)``
with the domain guarded: ``F r / phi`` is clipped to ``+-(1 - margin)`` and the
clipped samples counted. The fit works with ``mu = 1 / phi^2`` (``mu = 0`` is the
linear feedforward), in which the cost is smooth up to and including the
linear limit.
"""

from dataclasses import dataclass, field
import math
import time

import numpy as np
from scipy.optimize import least_squares

from .bases import feedforward_basis, feedforward_operator

__all__ = ['DOMAIN_MARGIN', 'wiener_nonlinearity', 'wiener_feedforward', 'control_relevant_cost',
           'WienerFit', 'fit_linear', 'fit_wiener', 'cost_landscape', 'gauss_newton']

#: Relative margin of the atanh domain guard.
DOMAIN_MARGIN = 1e-3


def wiener_nonlinearity(x, phi, margin=DOMAIN_MARGIN):
    """
    Guarded output nonlinearity ``h(x, phi) = phi * atanh(x / phi)`` (eq. 14).

    Parameters
    ----------
    x : numpy.ndarray
        Linear feedforward ``F(theta) r`` [A].
    phi : float
        Saturation parameter [A], > 0; ``inf`` gives ``h(x) = x``.
    margin : float
        ``x / phi`` is clipped to ``+-(1 - margin)``.

    Returns
    -------
    f : numpy.ndarray
        Feedforward [A], always finite.
    clipped : int
        Number of samples outside the guarded domain.

    """
    x = np.asarray(x, dtype=float)
    if math.isinf(phi):
        return x.copy(), 0
    if not (phi > 0.0):
        raise ValueError(f'phi = {phi!r} must be > 0')
    y = x / phi
    bound = 1.0 - margin
    clipped = int(np.count_nonzero(np.abs(y) > bound))
    if clipped:
        y = np.clip(y, -bound, bound)
    return phi * np.arctanh(y), clipped


def wiener_feedforward(theta, phi, basis, margin=DOMAIN_MARGIN):
    """
    ``f = h(F(theta) r, phi)`` with the domain guard; see :func:`wiener_nonlinearity`.

    Returns
    -------
    f : numpy.ndarray
        Feedforward [A], shape ``(N,)``.
    clipped : int
        Number of clipped samples.

    """
    return wiener_nonlinearity(feedforward_operator(theta, basis), phi, margin)


def control_relevant_cost(sp, f_target, f):
    """
    ``K = ||SP_hat (f_target - f)||^2`` (eq. 10) [m^2].

    Parameters
    ----------
    sp : wirebonder_ff.core.sensitivity.ProcessSensitivity
        The model SP_hat.
    f_target : numpy.ndarray
        Learned feedforward f_NOILC [A].
    f : numpy.ndarray
        Parameterised feedforward [A]; shape ``(N,)`` or ``(n, N)``.

    Returns
    -------
    float or numpy.ndarray
        Cost per row.

    """
    res = sp.apply(np.asarray(f_target) - np.asarray(f))
    return np.sum(res * res, axis=-1)


def _h_mu(x, mu, margin, with_mu=True):
    """Evaluate h and its derivatives in the mu = 1/phi^2 parameterisation."""
    if mu <= 0.0:
        return x.copy(), np.ones_like(x), x ** 3 / 3.0 if with_mu else None, 0
    kappa = math.sqrt(mu)
    y = kappa * x
    bound = 1.0 - margin
    out = np.abs(y) > bound
    clipped = int(np.count_nonzero(out))
    y = np.clip(y, -bound, bound)
    h = np.arctanh(y) / kappa
    dh_dx = 1.0 / (1.0 - y * y)
    if not with_mu:  # the global search holds mu fixed
        if clipped:
            dh_dx[out] = 0.0
        return h, dh_dx, None, clipped
    small = np.abs(y) < 0.1
    # dh/dmu = (y / (1 - y^2) - atanh(y)) / (2 kappa^3), by series where y is small.
    dh_dmu = np.empty_like(x)
    big = ~small
    dh_dmu[big] = (y[big] * dh_dx[big] - np.arctanh(y[big])) / (2.0 * kappa ** 3)
    ys = y[small] ** 2
    series = np.zeros_like(ys)
    for n in range(9, 0, -1):  # sum_n n / (2n + 1) y^(2n - 2)
        series = series * ys + n / (2.0 * n + 1.0)
    dh_dmu[small] = x[small] ** 3 * series
    if clipped:
        dh_dx[out] = 0.0
        dh_dmu[out] = -np.arctanh(y[out]) / (2.0 * kappa ** 3)
    return h, dh_dx, dh_dmu, clipped


@dataclass
class WienerFit:
    """
    Result of the control-relevant fit.

    Attributes
    ----------
    theta : numpy.ndarray
        ``[theta1, theta2]`` [A s/m, A s^2/m].
    phi : float
        Saturation parameter [A] (``inf`` for the linear fit).
    cost : float
        ``K(theta, phi)`` [m^2].
    relative_cost : float
        ``K / ||SP_hat f_NOILC||^2`` [-].
    std : dict
        Standard deviations from the Jacobian: ``theta1``, ``theta2``, ``phi``.
    clipped : int
        Samples at the domain guard in the optimum.
    seconds : float
        Wall time of the fit [s].
    grid : dict
        The global search: ``phi`` values and their best costs.
    preview_samples : int
        Preview of the reference beyond the loop delay it was fitted with (the
        identified drive delay; ``feedforward.preview_samples``) [samples].

    """

    theta: np.ndarray
    phi: float
    cost: float
    relative_cost: float
    std: dict = field(default_factory=dict)
    clipped: int = 0
    seconds: float = 0.0
    grid: dict = field(default_factory=dict)
    preview_samples: int = 0

    def as_dict(self):
        """Plain-Python summary for JSON/YAML."""
        return {'theta': [float(v) for v in self.theta],
                'phi': float(self.phi) if math.isfinite(self.phi) else None,
                'cost': float(self.cost), 'relative_cost': float(self.relative_cost),
                'std': {k: float(v) for k, v in self.std.items()},
                'clipped': int(self.clipped), 'seconds': float(self.seconds),
                'preview_samples': int(self.preview_samples)}

    @classmethod
    def from_dict(cls, data):
        """Rebuild a fit from :meth:`as_dict` output (``phi`` None is the linear fit)."""
        phi = data.get('phi')
        return cls(theta=np.asarray(data['theta'], dtype=float),
                   phi=math.inf if phi is None else float(phi), cost=float(data['cost']),
                   relative_cost=float(data['relative_cost']), std=dict(data.get('std', {})),
                   clipped=int(data.get('clipped', 0)), seconds=float(data.get('seconds', 0)),
                   preview_samples=int(data.get('preview_samples', 0)))


def _validate_fit_data(sp, f_target, r):
    f_target = np.asarray(f_target, dtype=float)
    r = np.asarray(r, dtype=float)
    if f_target.ndim != 1 or f_target.shape != r.shape:
        raise ValueError(f'f_NOILC {f_target.shape} and r {r.shape} must be 1-D of '
                         'equal length')
    if not (np.all(np.isfinite(f_target)) and np.all(np.isfinite(r))):
        raise ValueError('f_NOILC and r must be finite')
    if not np.any(f_target):
        raise ValueError('f_NOILC is zero: nothing to fit (run NOILC first)')
    return f_target, r


def fit_linear(sp, f_target, r):
    """
    Linear control-relevant fit (``phi -> inf``): least squares on eq. 10.

    Parameters
    ----------
    sp : wirebonder_ff.core.sensitivity.ProcessSensitivity
        The model SP_hat.
    f_target : numpy.ndarray
        f_NOILC [A].
    r : numpy.ndarray
        Reference of the trials f_NOILC was learned on [m].

    Returns
    -------
    WienerFit
        With ``phi = inf``.

    """
    t0 = time.perf_counter()
    f_target, r = _validate_fit_data(sp, f_target, r)
    basis = feedforward_basis(r, sp.sample_time)
    target = sp.apply(f_target)
    phi_cols = sp.apply(basis)
    theta, *_ = np.linalg.lstsq(phi_cols.T, target, rcond=None)
    res = target - theta @ phi_cols
    cost = float(res @ res)
    dof = max(r.size - 2, 1)
    cov = np.linalg.inv(phi_cols @ phi_cols.T) * cost / dof
    return WienerFit(theta=theta, phi=math.inf, cost=cost,
                     relative_cost=cost / float(target @ target),
                     std={'theta1': math.sqrt(cov[0, 0]), 'theta2': math.sqrt(cov[1, 1])},
                     seconds=time.perf_counter() - t0)


def gauss_newton(evaluate, theta, iterations=30, rtol=1e-12):
    """
    Gauss-Newton with backtracking on a least-squares problem in theta.

    Parameters
    ----------
    evaluate : callable
        ``evaluate(theta) -> (residual, jacobian)``.
    theta : array_like
        Start.
    iterations : int
        Most steps.
    rtol : float
        Stop when a step lowers the cost by less than ``rtol`` of it.

    Returns
    -------
    tuple
        ``(theta, cost)`` with ``cost = ||residual||^2``; the cost never increases.

    """
    theta = np.array(theta, dtype=float)
    res, jac = evaluate(theta)
    cost = float(res @ res)
    for _ in range(iterations):
        step, *_ = np.linalg.lstsq(jac, -res, rcond=None)
        for _ in range(30):  # backtracking keeps the cost decreasing
            trial = theta + step
            res_t, jac_t = evaluate(trial)
            cost_t = float(res_t @ res_t)
            if cost_t <= cost:
                break
            step *= 0.5
        else:
            break
        converged = cost - cost_t <= rtol * cost
        theta, res, jac, cost = trial, res_t, jac_t, cost_t
        if converged:
            break
    return theta, cost


class _Problem:
    """Scaled residuals ``SP_hat (f - h) / sigma`` and their Jacobian."""

    def __init__(self, sp, f_target, basis, margin):
        self.sp = sp
        self.scale = 1.0 / sp.gain_scale
        self.target = sp.apply(f_target) * self.scale
        self.basis = basis
        self.margin = margin
        self.filtered_basis = sp.apply(basis) * self.scale

    def residual_and_jacobian(self, theta, mu, with_mu=True):
        x = feedforward_operator(theta, self.basis)
        h, dh_dx, dh_dmu, clipped = _h_mu(x, mu, self.margin, with_mu)
        stacked = np.empty((4 if with_mu else 3, x.size))
        stacked[0] = h
        np.multiply(dh_dx, self.basis[0], out=stacked[1])
        np.multiply(dh_dx, self.basis[1], out=stacked[2])
        if with_mu:
            stacked[3] = dh_dmu
        filtered = self.sp.apply(stacked)
        filtered *= self.scale
        res = self.target - filtered[0]
        return res, -filtered[1:].T, clipped

    def theta_for_mu(self, theta, mu, iterations=30, rtol=1e-12):
        """Gauss-Newton on theta with mu fixed."""
        return gauss_newton(lambda t: self.residual_and_jacobian(t, mu, with_mu=False)[:2],
                            theta, iterations, rtol)


def fit_wiener(sp, f_target, r, grid_points=24, phi_range=(0.6, 60.0),
               margin=DOMAIN_MARGIN):
    """
    Control-relevant Wiener fit (eq. 10-11): global search, then local refine.

    The global search runs over ``phi`` on a log grid relative to the peak of
    ``|f_NOILC|`` (plus the linear limit), solving theta at each grid value by
    Gauss-Newton from its neighbour's solution; the best grid point starts a
    trust-region least-squares refine of ``(theta1, theta2, mu = 1/phi^2)`` with
    the analytic Jacobian.

    Parameters
    ----------
    sp : wirebonder_ff.core.sensitivity.ProcessSensitivity
        The model SP_hat.
    f_target : numpy.ndarray
        f_NOILC [A].
    r : numpy.ndarray
        Reference of the trials f_NOILC was learned on [m].
    grid_points : int
        Number of phi values in the global search.
    phi_range : tuple of float
        Range of phi relative to ``max |f_NOILC|``.
    margin : float
        Domain guard margin.

    Returns
    -------
    WienerFit
        The optimum, with the global search in ``grid``.

    """
    t0 = time.perf_counter()
    f_target, r = _validate_fit_data(sp, f_target, r)
    if grid_points < 2:
        raise ValueError('grid_points must be >= 2')
    basis = feedforward_basis(r, sp.sample_time)
    prob = _Problem(sp, f_target, basis, margin)
    peak = float(np.max(np.abs(f_target)))
    lin = fit_linear(sp, f_target, r)
    phis = peak * np.geomspace(phi_range[1], phi_range[0], grid_points)
    costs = np.empty(grid_points)
    thetas = np.empty((grid_points, 2))
    theta = lin.theta
    for i, phi in enumerate(phis):  # from weak to strong saturation, warm-started
        theta, costs[i] = prob.theta_for_mu(theta, 1.0 / phi ** 2)
        thetas[i] = theta
    lin_cost = lin.cost * prob.scale ** 2
    best = int(np.argmin(costs))
    if lin_cost <= costs[best]:
        start = np.array([*lin.theta, 0.0])
    else:
        start = np.array([*thetas[best], 1.0 / phis[best] ** 2])

    def fun(p):
        return prob.residual_and_jacobian(p[:2], max(p[2], 0.0))[0]

    def jac(p):
        return prob.residual_and_jacobian(p[:2], max(p[2], 0.0))[1]

    mu_hi = (1.0 / (0.05 * peak)) ** 2
    sol = least_squares(fun, start, jac=jac, bounds=([-np.inf, -np.inf, 0.0],
                                                     [np.inf, np.inf, mu_hi]),
                        method='trf', x_scale='jac', xtol=1e-15, ftol=1e-15, gtol=1e-15,
                        max_nfev=200)
    p = sol.x
    res, jmat, clipped = prob.residual_and_jacobian(p[:2], p[2])
    cost_scaled = float(res @ res)
    if cost_scaled > min(costs[best], lin_cost):  # never worse than the search
        p = start
        res, jmat, clipped = prob.residual_and_jacobian(p[:2], p[2])
        cost_scaled = float(res @ res)
    mu = float(p[2])
    phi = 1.0 / math.sqrt(mu) if mu > 0.0 else math.inf
    dof = max(r.size - 3, 1)
    std = {}
    try:
        cov = np.linalg.inv(jmat.T @ jmat) * cost_scaled / dof
        std = {'theta1': math.sqrt(cov[0, 0]), 'theta2': math.sqrt(cov[1, 1])}
        if mu > 0.0:
            std['phi'] = math.sqrt(cov[2, 2]) * 0.5 * mu ** -1.5
    except np.linalg.LinAlgError:
        pass
    cost = cost_scaled / prob.scale ** 2
    return WienerFit(theta=np.array(p[:2]), phi=phi, cost=cost,
                     relative_cost=cost_scaled / float(prob.target @ prob.target),
                     std=std, clipped=clipped, seconds=time.perf_counter() - t0,
                     grid={'phi': phis.tolist(),
                           'cost': (costs / prob.scale ** 2).tolist(),
                           'theta2': thetas[:, 1].tolist()})


def cost_landscape(sp, f_target, r, theta1, phis, theta2s, margin=DOMAIN_MARGIN):
    """
    ``K(theta1, theta2, phi)`` on a grid at fixed theta1 (paper Fig. 6).

    Parameters
    ----------
    sp : wirebonder_ff.core.sensitivity.ProcessSensitivity
        The model SP_hat.
    f_target, r : numpy.ndarray
        f_NOILC [A] and its reference [m].
    theta1 : float
        Velocity parameter held fixed [A s/m].
    phis : numpy.ndarray
        Saturation parameters [A], shape ``(n_phi,)``.
    theta2s : numpy.ndarray
        Mass parameters [A s^2/m], shape ``(n_theta2,)``.
    margin : float
        Domain guard margin.

    Returns
    -------
    numpy.ndarray
        Costs [m^2], shape ``(n_phi, n_theta2)``.

    """
    f_target, r = _validate_fit_data(sp, f_target, r)
    basis = feedforward_basis(r, sp.sample_time)
    out = np.empty((len(phis), len(theta2s)))
    x = theta1 * basis[0][None, :] + np.asarray(theta2s)[:, None] * basis[1][None, :]
    for i, phi in enumerate(phis):
        h, _ = wiener_nonlinearity(x, phi, margin)
        out[i] = control_relevant_cost(sp, f_target, h)
    return out
