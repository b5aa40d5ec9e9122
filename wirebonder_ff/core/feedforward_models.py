"""
Feedforward model classes and their control-relevant fit.

A model is a basis selection and an output nonlinearity (see
:mod:`wirebonder_ff.core.nonlinearity`)::

    f = h(Psi(r) theta),   Psi(r) = feedforward_basis(r, Ts, bases)

Every candidate is fitted with the paper's control-relevant cost (eq. 10)
``K = ||SP_hat (f_NOILC - h(Psi(r) theta))||^2``: a global stage where the
problem is not convex (the phi grid of :func:`~wirebonder_ff.core.wiener.fit_wiener`
for ``atanh`` and ``algebraic``; for ``monotone`` the starts of the identity and
of the fitted atanh and algebraic curves, projected on the knots), then
trust-region least squares with the analytic Jacobian. The parameter
uncertainty is ``cov = (J^T J)^-1 K / (n - p)``.

A model whose ``inverse`` is ``simulated`` replaces the velocity,
acceleration and coulomb rows by the sample-by-sample inverse of the rigid body
with Coulomb friction (:mod:`wirebonder_ff.core.simulated_inverse`; its jerk and
snap gains a current-loop lag or a flexible mode, its ripple gains a force
ripple). It is fitted by the output error of the training trial's closed loop
through the model (:class:`~wirebonder_ff.core.closed_loop_model.ClosedLoopModel`,
the reason in its docstring): from the fit of the same bases as rows,
trust-region least squares on ``(theta, v_s, ripple period, phi)`` with a
forward-difference Jacobian.

The choice between them (:func:`~wirebonder_ff.core.model_choice.choose_model`)
is by K-fold cross-validation over the moves of the training task, with a tie
rule for the number of parameters; see its docstring for why.
"""

from dataclasses import dataclass, field, replace
import math
import time

import numpy as np
from scipy.optimize import least_squares

from .bases import (COULOMB_VELOCITY, DEFAULT_BASES, feedforward_basis, feedforward_operator,
                    operator_jacobian, RIPPLE_BASES, RIPPLE_PERIOD, validate_bases)
from .nonlinearity import make_nonlinearity, Monotone, NONLINEARITIES
from .shape_search import search_scalar, SHAPE_RANGES
from .simulated_inverse import INVERSE_BASES, INVERSES, simulated_inverse
from .wiener import _validate_fit_data, DOMAIN_MARGIN, gauss_newton

__all__ = ['ModelSpec', 'CANDIDATES', 'DEFAULT_CANDIDATES', 'LEAST_RIPPLE_PERIOD',
           'check_ripple_period', 'with_ripple_period', 'parse_candidate',
           'ModelFit', 'fit_model', 'model_feedforward', 'predicted_error']

#: Output nonlinearities a ``simulated`` model may have (those the model plant inverts).
SIMULATED_NONLINEARITIES = ('atanh', 'algebraic', 'identity')


@dataclass(frozen=True)
class ModelSpec:
    """
    One model class: its basis and its nonlinearity.

    Attributes
    ----------
    name : str
        Key in results.json ``models``.
    bases : tuple of str
        Basis names, see :data:`~wirebonder_ff.core.bases.BASES`.
    nonlinearity : str
        One of :data:`~wirebonder_ff.core.nonlinearity.NONLINEARITIES`.
    coulomb_velocity : float
        Smoothing velocity of the ``coulomb`` basis [m/s]; 0: estimated from the
        data by the fit (one more parameter).
    knots : int
        Number of knots of a ``monotone`` nonlinearity.
    ripple_period : float
        Period of the ``ripple_sin`` / ``ripple_cos`` bases [m]; 0: estimated
        from the data by the fit (one more parameter).
    inverse : str
        ``bases`` (the rows of the reference) or ``simulated`` (the simulated
        inverse of the rigid body with friction; bases from velocity,
        acceleration, coulomb; h atanh, algebraic or identity).
    current_lag : float or None
        A simulated inverse with ``jerk`` and ``snap``: the model plant has a
        current-loop lag of this time constant [s] besides its mode (the output
        dynamics split by :func:`~.closed_loop_model.split_dynamics`); 0:
        estimated by the fit (one more parameter); None: no lag, the jerk and
        snap gains are the mode alone.

    """

    name: str
    bases: tuple = DEFAULT_BASES
    nonlinearity: str = 'atanh'
    coulomb_velocity: float = COULOMB_VELOCITY
    knots: int = 4
    ripple_period: float = 0.0
    inverse: str = 'bases'
    current_lag: object = None

    def __post_init__(self):
        """Validate; raise ``ValueError`` naming the bad field."""
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f'model name {self.name!r} must be a non-empty string')
        object.__setattr__(self, 'bases', validate_bases(self.bases))
        if self.nonlinearity not in NONLINEARITIES:
            raise ValueError(f'model {self.name}: nonlinearity {self.nonlinearity!r} must be '
                             f'one of {", ".join(NONLINEARITIES)}')
        if not (math.isfinite(self.coulomb_velocity) and self.coulomb_velocity >= 0.0):
            raise ValueError(f'model {self.name}: coulomb_velocity must be finite and >= 0')
        if not (isinstance(self.knots, int) and 1 <= self.knots <= 16):
            raise ValueError(f'model {self.name}: knots = {self.knots!r} must be in 1 .. 16')
        if not (math.isfinite(self.ripple_period) and self.ripple_period >= 0.0):
            raise ValueError(f'model {self.name}: ripple_period must be finite and >= 0')
        if self.inverse not in INVERSES:
            raise ValueError(f'model {self.name}: inverse {self.inverse!r} must be one of '
                             f'{", ".join(INVERSES)}')
        if self.simulated:
            if any(b not in INVERSE_BASES for b in self.bases) or \
                    'acceleration' not in self.bases:
                raise ValueError(f'model {self.name}: a simulated inverse needs bases from '
                                 f'{", ".join(INVERSE_BASES)} with acceleration')
            if self.nonlinearity not in SIMULATED_NONLINEARITIES:
                raise ValueError(f'model {self.name}: a simulated inverse needs nonlinearity '
                                 f'{", ".join(SIMULATED_NONLINEARITIES)}')
        if self.current_lag is not None:
            lag = self.current_lag
            if isinstance(lag, bool) or not isinstance(lag, (int, float)) or \
                    not (math.isfinite(lag) and lag >= 0.0):
                raise ValueError(f'model {self.name}: current_lag = {lag!r} must be None or '
                                 'finite and >= 0')
            if not (self.simulated and 'jerk' in self.bases and 'snap' in self.bases):
                raise ValueError(f'model {self.name}: a current_lag needs a simulated inverse '
                                 'with jerk and snap')
            object.__setattr__(self, 'current_lag', float(lag))

    @property
    def simulated(self):
        """Whether x is the simulated inverse (not the rows ``Psi(r) theta``)."""
        return self.inverse == 'simulated'

    @property
    def ripple(self):
        """Whether the model has a ripple basis."""
        return any(b in RIPPLE_BASES for b in self.bases)

    @property
    def n_parameters(self):
        """Count the fitted parameters (theta plus those of h)."""
        extra = {'identity': 0, 'atanh': 1, 'algebraic': 1, 'monotone': self.knots}
        estimated = int(self.ripple and self.ripple_period == 0.0) + \
            int('coulomb' in self.bases and self.coulomb_velocity == 0.0) + \
            int(self.current_lag == 0.0)
        return len(self.bases) + extra[self.nonlinearity] + estimated

    def as_dict(self):
        """Plain-Python form."""
        out = {'bases': list(self.bases), 'nonlinearity': self.nonlinearity}
        if 'coulomb' in self.bases:
            out['coulomb_velocity'] = float(self.coulomb_velocity)
        if self.nonlinearity == 'monotone':
            out['knots'] = int(self.knots)
        if self.ripple:
            out['ripple_period'] = float(self.ripple_period)
        if self.simulated:
            out['inverse'] = self.inverse
        if self.current_lag is not None:
            out['current_lag'] = self.current_lag
        return out


_VA = DEFAULT_BASES
_VAC = ('velocity', 'acceleration', 'coulomb')
_EST = {'coulomb_velocity': 0.0}  # the named Coulomb models estimate the smoothing

#: Named model classes that ``fit.candidates`` may list.
CANDIDATES = {
    'paper': ModelSpec('paper', _VA, 'atanh'),
    'linear': ModelSpec('linear', _VA, 'identity'),
    'coulomb': ModelSpec('coulomb', _VAC, 'atanh', **_EST),
    'algebraic': ModelSpec('algebraic', _VA, 'algebraic'),
    'coulomb_algebraic': ModelSpec('coulomb_algebraic', _VAC, 'algebraic', **_EST),
    'monotone': ModelSpec('monotone', _VA, 'monotone'),
    'coulomb_monotone': ModelSpec('coulomb_monotone', _VAC, 'monotone', **_EST),
    'monotone8': ModelSpec('monotone8', _VA, 'monotone', knots=8),
    'jerk': ModelSpec('jerk', _VA + ('jerk',), 'atanh'),
    'flex': ModelSpec('flex', _VA + ('jerk', 'snap'), 'atanh'),
    'coulomb_flex': ModelSpec('coulomb_flex', _VAC + ('jerk', 'snap'), 'atanh', **_EST),
    'ripple': ModelSpec('ripple', _VA + RIPPLE_BASES, 'atanh'),
    'full': ModelSpec('full', _VAC + ('jerk', 'snap') + RIPPLE_BASES, 'algebraic', **_EST),
    'inverse': ModelSpec('inverse', _VAC, 'atanh', inverse='simulated', **_EST),
    'inverse_algebraic': ModelSpec('inverse_algebraic', _VAC, 'algebraic', inverse='simulated',
                                   **_EST),
    'inverse_lag': ModelSpec('inverse_lag', _VAC + ('jerk',), 'atanh', inverse='simulated',
                             **_EST),
    'inverse_flex': ModelSpec('inverse_flex', _VAC + ('jerk', 'snap'), 'atanh',
                              inverse='simulated', **_EST),
    'inverse_ripple': ModelSpec('inverse_ripple', _VAC + RIPPLE_BASES, 'atanh',
                                inverse='simulated', **_EST),
    'inverse_full': ModelSpec('inverse_full', _VAC + ('jerk', 'snap') + RIPPLE_BASES,
                              'algebraic', inverse='simulated', current_lag=0.0, **_EST),
}

#: The default ``fit.candidates``: the paper's model, the linear one it replaces, one model
#: per deviation of the plant from it (Coulomb friction; a saturation that is not a tanh;
#: a current-loop lag: jerk; a flexible mode: jerk and snap, the rigid-plus-mode inverse
#: ``m (a + 2 zeta / w j + snap / w^2)``; a force ripple: the rigid rows divided by
#: ``1 + c . (sin, cos)(2 pi r / P)``, P estimated from the data), friction with a mode
#: (``coulomb_flex``: 9.7 x the floor on 3 % with 550 Hz, where ``coulomb`` gave 56 x), all
#: at once, the learned monotone inverse (4 knots with Coulomb friction, 8 without) for a
#: saturation of no known shape, and the simulated inverse of the rigid body with Coulomb
#: friction (``inverse``, ``inverse_algebraic``: what the friction does within the sample of
#: a move start, which no row of the reference expresses), also with a lag, a mode or a
#: ripple (``inverse_lag``, ``inverse_flex``, ``inverse_ripple``; 0.95 / 0.94 / 1.08 x the
#: floor on 3 % friction with 2 kHz, 550 Hz, 2 % / 40 mm, the first two refined on their
#: model (:mod:`.refined_inverse`), the ripple's period found by identification, where the
#: rows gave 11.1 / 9.7 / 142 x) and all of it with a lag besides the mode
#: (``inverse_full``: 1.02 x on the combined plant, session 10). On the
#: rigid stage jerk and snap
#: only fit f_NOILC's own small systematic errors: the choice rule (significance, noise
#: tie) keeps them out.
DEFAULT_CANDIDATES = tuple(CANDIDATES[k] for k in
                           ('paper', 'linear', 'coulomb', 'algebraic', 'coulomb_algebraic',
                            'coulomb_monotone', 'monotone8', 'jerk', 'flex', 'coulomb_flex',
                            'ripple', 'full', 'inverse', 'inverse_algebraic', 'inverse_lag',
                            'inverse_flex', 'inverse_ripple', 'inverse_full'))


def parse_candidate(text):
    """
    Model class from a ``fit.candidates`` entry.

    Parameters
    ----------
    text : str
        A name of :data:`CANDIDATES`, or ``'[name=]basis+basis+...:nonlinearity'``,
        e.g. ``'velocity+acceleration+jerk:algebraic'``; ``':nonlinearity:simulated'``
        makes the simulated inverse of those bases (its Coulomb smoothing estimated).

    Returns
    -------
    ModelSpec

    """
    text = str(text).strip()
    if text in CANDIDATES:
        return CANDIDATES[text]
    name, _, body = text.rpartition('=')
    bases, sep, nonlin = body.partition(':')
    if not sep:
        raise ValueError(f'fit.candidates entry {text!r} must be one of '
                         f'{", ".join(CANDIDATES)} or "basis+basis:nonlinearity"')
    nonlin, _, inverse = nonlin.partition(':')
    bases = tuple(b.strip() for b in bases.split('+'))
    inverse = inverse.strip() or 'bases'
    extra = {'coulomb_velocity': 0.0} if inverse == 'simulated' else {}
    return ModelSpec(name.strip() or body, bases, nonlin.strip(), inverse=inverse, **extra)


#: Least ripple period a model may be given [m] (the least ``feedforward.ripple_period``).
LEAST_RIPPLE_PERIOD = 1e-6


def check_ripple_period(period):
    """
    Validate a given ripple period (``fit.ripple_period``).

    Parameters
    ----------
    period : float
        The period [m]; 0: estimated from the trials.

    Raises
    ------
    ValueError
        Unless 0 or finite and at least :data:`LEAST_RIPPLE_PERIOD`.

    """
    if not (math.isfinite(period) and (period == 0.0 or period >= LEAST_RIPPLE_PERIOD)):
        raise ValueError(f'a ripple period must be 0 (estimated from the trials) or at least '
                         f'{LEAST_RIPPLE_PERIOD:g} m, got {period!r}')


def with_ripple_period(specs, period):
    """
    Give the ripple models that estimate their period a known one.

    A linear motor's force ripple repeats with its magnet pole pitch, a number of
    its data sheet. A training task that travels less than a period leaves the
    period poorly determined (the rows' estimate of a 20 mm period from 10 mm of
    travel is 1 % off, which a task reaching 16 mm pays with 2.7 x its error);
    given, only the amplitude and phase are fitted, linearly in theta.

    Parameters
    ----------
    specs : sequence of ModelSpec or str
        The candidates (:func:`parse_candidate` strings accepted).
    period : float
        The period [m]; 0 leaves every spec as it is.

    Returns
    -------
    list of ModelSpec
        The specs, those with ripple bases and ``ripple_period`` 0 given ``period``.

    """
    check_ripple_period(period)
    specs = [parse_candidate(c) if isinstance(c, str) else c for c in specs]
    if period == 0.0:
        return specs
    return [replace(s, ripple_period=float(period)) if s.ripple and s.ripple_period == 0.0
            else s for s in specs]


def model_feedforward(r, sample_time, bases, theta, nonlinearity, params=None,
                      coulomb_velocity=COULOMB_VELOCITY, margin=DOMAIN_MARGIN,
                      ripple_period=RIPPLE_PERIOD, inverse='bases'):
    """
    Compute the feedforward of a model for one reference, as the controller does.

    Parameters
    ----------
    r : numpy.ndarray
        Reference [m], shape ``(N,)``.
    sample_time : float
        Ts [s].
    bases : sequence of str
        Basis names.
    theta : array_like
        One gain per basis [A per unit of the basis].
    nonlinearity : str or Nonlinearity
        Name (with ``params``) or instance.
    params : dict, optional
        Persistent parameters of the nonlinearity (``{'phi': ...}``,
        ``{'knots': [...], 'log_slopes': [...]}``).
    coulomb_velocity : float
        Smoothing velocity of the ``coulomb`` basis [m/s].
    margin : float
        Domain guard margin.
    ripple_period : float
        Period of the ripple bases [m].
    inverse : str
        ``bases`` or ``simulated`` (:data:`~wirebonder_ff.core.simulated_inverse.INVERSES`).

    Returns
    -------
    f : numpy.ndarray
        Feedforward [A], shape ``(N,)``, finite.
    clipped : int
        Samples at the domain guard.

    """
    h = nonlinearity if not isinstance(nonlinearity, str) else \
        make_nonlinearity(nonlinearity, params)
    if inverse == 'simulated':
        return h(simulated_inverse(r, sample_time, theta, bases, coulomb_velocity,
                                   ripple_period), margin)
    if inverse != 'bases':
        raise ValueError(f'inverse {inverse!r} must be one of {", ".join(INVERSES)}')
    basis = feedforward_basis(r, sample_time, bases, coulomb_velocity, ripple_period)
    theta = np.asarray(theta, dtype=float)
    if theta.shape != (len(basis),) or not np.all(np.isfinite(theta)):
        raise ValueError(f'feedforward.theta = {theta.tolist()} must be {len(basis)} finite '
                         f'values, one per basis {list(bases)}')
    return h(feedforward_operator(theta, basis, bases), margin)


@dataclass
class ModelFit:
    """
    A fitted model.

    Attributes
    ----------
    spec : ModelSpec
        The model class.
    theta : numpy.ndarray
        One gain per basis.
    nonlinearity : Nonlinearity
        The fitted h.
    cost : float
        ``K`` on the residual samples used [m^2].
    relative_cost : float
        ``K / ||SP_hat f_NOILC||^2`` on the same samples [-].
    std : dict
        Standard deviations: ``theta`` (list, one per basis) and those of the
        nonlinearity's parameters (``phi`` or ``log_slopes``).
    clipped : int
        Samples at the domain guard in the optimum.
    seconds : float
        Wall time [s].
    cv : dict
        Cross-validation, filled by :func:`~wirebonder_ff.core.model_choice.choose_model`.
    grid : dict
        The phi search (``phi``, ``cost``) of atanh and algebraic fits.
    preview_samples : int
        Preview of the reference beyond the loop delay it was fitted with (the
        identified drive delay; ``feedforward.preview_samples``) [samples].
    ripple_period : float
        Period of the ripple bases [m]: the spec's, or the one estimated from
        the data when the spec's is 0.
    coulomb_velocity : float
        Smoothing velocity of the ``coulomb`` basis [m/s], likewise.
    current_lag : float
        The model plant's current-loop lag besides its mode [s] (a spec with a
        ``current_lag``: the given or the estimated one); 0: none.

    """

    spec: ModelSpec
    theta: np.ndarray
    nonlinearity: object
    cost: float
    relative_cost: float
    std: dict = field(default_factory=dict)
    clipped: int = 0
    seconds: float = 0.0
    cv: dict = field(default_factory=dict)
    grid: dict = field(default_factory=dict)
    preview_samples: int = 0
    ripple_period: float = RIPPLE_PERIOD
    coulomb_velocity: float = COULOMB_VELOCITY
    current_lag: float = 0.0

    @property
    def n_parameters(self):
        """Count the fitted parameters."""
        return self.spec.n_parameters

    def parameters(self):
        """``{'theta': [...], **nonlinearity parameters}`` (floats and lists)."""
        return {'theta': [float(v) for v in self.theta], **self.nonlinearity.parameters()}

    def feedforward(self, r, sample_time, margin=DOMAIN_MARGIN):
        """``(f, clipped)`` of this model for a reference; see :func:`model_feedforward`."""
        return model_feedforward(r, sample_time, self.spec.bases, self.theta,
                                 self.nonlinearity, coulomb_velocity=self.coulomb_velocity,
                                 margin=margin, ripple_period=self.ripple_period,
                                 inverse=self.spec.inverse)

    def as_dict(self):
        """results.json ``models`` entry."""
        out = self.spec.as_dict()
        out.update({'parameters': self.parameters(), 'n_parameters': self.n_parameters,
                    'cost': float(self.cost), 'relative_cost': float(self.relative_cost),
                    'std': self.std, 'clipped': int(self.clipped),
                    'seconds': float(self.seconds),
                    'preview_samples': int(self.preview_samples)})
        if self.spec.ripple:
            out['fitted_ripple_period'] = float(self.ripple_period)
        if 'coulomb' in self.spec.bases:
            out['fitted_coulomb_velocity'] = float(self.coulomb_velocity)
        if self.spec.current_lag is not None:
            out['fitted_current_lag'] = float(self.current_lag)
        if self.cv:
            out['cv'] = self.cv
        return out

    @classmethod
    def from_dict(cls, name, data):
        """Rebuild from :meth:`as_dict` output."""
        spec = ModelSpec(name, tuple(data['bases']), data['nonlinearity'],
                         float(data.get('coulomb_velocity', COULOMB_VELOCITY)),
                         int(data.get('knots', 4)), float(data.get('ripple_period', 0.0)),
                         str(data.get('inverse', 'bases')), data.get('current_lag'))
        params = dict(data['parameters'])
        theta = np.asarray(params.pop('theta'), dtype=float)
        if theta.shape != (len(spec.bases),):
            raise ValueError(f'model {name}: theta has {theta.size} values, bases '
                             f'{len(spec.bases)}')
        return cls(spec=spec, theta=theta,
                   nonlinearity=make_nonlinearity(spec.nonlinearity, params),
                   cost=float(data['cost']), relative_cost=float(data['relative_cost']),
                   std=dict(data.get('std', {})), clipped=int(data.get('clipped', 0)),
                   seconds=float(data.get('seconds', 0.0)), cv=dict(data.get('cv', {})),
                   preview_samples=int(data.get('preview_samples', 0)),
                   ripple_period=float(data.get('fitted_ripple_period', RIPPLE_PERIOD)),
                   current_lag=float(data.get('fitted_current_lag', 0.0)),
                   coulomb_velocity=float(data.get('fitted_coulomb_velocity',
                                                   spec.coulomb_velocity or COULOMB_VELOCITY)))


class _ModelProblem:
    """Scaled, weighted residuals ``w SP_hat (f - h(Psi theta)) / sigma`` and Jacobian."""

    def __init__(self, sp, f_target, basis, margin, weights, bases=None):
        self.sp = sp
        self.scale = 1.0 / sp.gain_scale
        self.w = weights
        self.target = sp.apply(f_target) * self.scale
        if weights is not None:
            self.target *= weights
        self.basis = basis
        self.margin = margin
        self.nb = len(basis)
        self.bases = bases if bases is not None and any(b in RIPPLE_BASES for b in bases) \
            else None  # only a ripple model needs the names (its operator is not linear)

    def residual_and_jacobian(self, theta, h, with_p=True):
        if self.bases is None:
            x, dx = feedforward_operator(theta, self.basis), self.basis
        else:
            x, dx = operator_jacobian(theta, self.basis, self.bases)
        hx, dh_dx, dh_dp, clipped = h.derivatives(x, self.margin)
        n_p = dh_dp.shape[0] if with_p else 0
        stacked = np.empty((1 + self.nb + n_p, x.size))
        stacked[0] = hx
        for i in range(self.nb):
            np.multiply(dh_dx, dx[i], out=stacked[1 + i])
        if n_p:
            stacked[1 + self.nb:] = dh_dp
        filtered = self.sp.apply(stacked)
        filtered *= self.scale
        if self.w is not None:
            filtered *= self.w
        res = self.target - filtered[0]
        return res, -filtered[1:].T, clipped

    def theta_for_h(self, theta, h, iterations=30, rtol=1e-12):
        """Gauss-Newton on theta with h fixed (:func:`~wirebonder_ff.core.wiener.gauss_newton`)."""
        return gauss_newton(lambda t: self.residual_and_jacobian(t, h, with_p=False)[:2],
                            theta, iterations, rtol)

    def theta_and_h(self, theta, h, iterations=8, rtol=1e-12):
        """Gauss-Newton on ``(theta, p)`` from a start, p clipped to h's bounds; the cost."""
        nb = self.nb
        lower, upper = h.bounds

        def evaluate(q):
            res, jac, _ = self.residual_and_jacobian(
                q[:nb], h.with_vector(np.clip(q[nb:], lower, upper)))
            return res, jac

        q, cost = gauss_newton(evaluate, np.concatenate([theta, h.vector]), iterations, rtol)
        return q[:nb], h.with_vector(np.clip(q[nb:], lower, upper)), cost

    def refine(self, theta, h, lower, upper):
        """Trust-region least squares on ``(theta, p)`` from a start."""
        nb = self.nb
        start = np.concatenate([theta, h.vector])
        start = np.clip(start, lower, upper)

        def split(p):
            return p[:nb], h.with_vector(np.maximum(p[nb:], lower[nb:]))

        def fun(p):
            return self.residual_and_jacobian(*split(p))[0]

        def jac(p):
            return self.residual_and_jacobian(*split(p))[1]

        sol = least_squares(fun, start, jac=jac, bounds=(lower, upper), method='trf',
                            x_scale='jac', xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=200)
        return split(sol.x)


def _peak_of(x):
    return float(np.max(np.abs(x))) if x.size else 0.0


def fit_model(sp, f_target, r, spec, weights=None, grid_points=24, phi_range=(0.6, 60.0),
              margin=DOMAIN_MARGIN, closed_loop=None, start=None):
    """
    Control-relevant fit of one model class (eq. 10-11 for any basis and h).

    Parameters
    ----------
    sp : wirebonder_ff.core.sensitivity.ProcessSensitivity
        The model SP_hat.
    f_target : numpy.ndarray
        f_NOILC [A], shape ``(N,)``.
    r : numpy.ndarray
        Reference of the trials f_NOILC was learned on [m].
    spec : ModelSpec or str
        The model class (a :func:`parse_candidate` string is accepted).
    weights : numpy.ndarray, optional
        Weights (0 or 1) of the filtered residual's samples, shape ``(N,)``;
        cross-validation leaves a move out with zeros. Default all ones.
    grid_points : int
        Number of phi values in the global search (atanh, algebraic).
    phi_range : tuple of float
        Range of phi relative to ``max |f_NOILC|``.
    margin : float
        Domain guard margin.
    closed_loop : wirebonder_ff.core.closed_loop_model.ClosedLoopModel, optional
        The training trials' loop; required by a ``simulated`` model, whose
        cost is the output error through it (``r`` must be its reference
        previewed by the loop and drive delays, as for every model).
    start : ModelFit, optional
        A fit of the same ``simulated`` model to start from (the folds of the
        cross-validation start from the fit on all the data).

    Returns
    -------
    ModelFit
        The optimum. For ``[velocity, acceleration]`` with ``atanh`` and no
        weights this is :func:`~wirebonder_ff.core.wiener.fit_wiener`'s
        optimum (the same algorithm, the same grid, the same refine).

    """
    t0 = time.perf_counter()
    spec = parse_candidate(spec) if isinstance(spec, str) else spec
    f_target, r = _validate_fit_data(sp, f_target, r)
    if grid_points < 2:
        raise ValueError('grid_points must be >= 2')
    if weights is not None:
        weights = np.asarray(weights, dtype=float)
        if weights.shape != r.shape or not np.all(np.isfinite(weights)) \
                or np.any(weights < 0.0) or not np.any(weights):
            raise ValueError('weights must be finite, >= 0, not all zero, one per sample')
    if spec.simulated:
        fit = _fit_simulated(sp, f_target, r, spec, weights, grid_points, phi_range, margin,
                             closed_loop, start)
        fit.seconds = time.perf_counter() - t0
        return fit
    estimated = [n for n, on in (('coulomb_velocity', 'coulomb' in spec.bases),
                                 ('ripple_period', spec.ripple)) if on and not getattr(spec, n)]
    shapes = {'coulomb_velocity': spec.coulomb_velocity or COULOMB_VELOCITY,
              'ripple_period': spec.ripple_period or RIPPLE_PERIOD}
    args = (sp, f_target, r, weights, grid_points, phi_range, margin)
    grids = {}
    if estimated:
        # A first fit (without the ripple rows when their period is unknown) gives the
        # start of theta and h; each scale from the cost after Gauss-Newton on both (with
        # h fixed a 0.7 % error of phi hides the period); a second, local pass from the
        # fit at the first estimates refines them.
        start = replace(spec, bases=tuple(b for b in spec.bases if b not in RIPPLE_BASES)) \
            if 'ripple_period' in estimated else spec
        fit = _fit_at(*args, start, **shapes)
        theta = np.zeros(len(spec.bases))
        theta[[spec.bases.index(b) for b in start.bases]] = fit.theta
        scale = {'ripple_period': float(np.ptp(r)),
                 'coulomb_velocity': _peak_of(feedforward_basis(r, sp.sample_time,
                                                                ('velocity',))[0])}
        for local in (False, True):
            for name in estimated:
                cost = _shape_cost(sp, f_target, r, spec, weights, margin, theta,
                                   fit.nonlinearity, shapes, name)
                if local:
                    shapes[name], _ = search_scalar(cost, shapes[name], (1 / 1.05, 1.05), 3,
                                                    xatol=1e-9)
                else:
                    shapes[name], grid = search_scalar(cost, scale[name], SHAPE_RANGES[name])
                    grids[name] = grid
            fit = _fit_at(*args, spec, **shapes)
            theta = fit.theta
    else:
        fit = _fit_at(*args, spec, **shapes)
    fit.grid.update({f'{name}_search': grid for name, grid in grids.items()})
    fit.seconds = time.perf_counter() - t0
    return fit


def _shape_cost(sp, f_target, r, spec, weights, margin, theta, h, shapes, name):
    """Return ``cost(value)`` of one scale: Gauss-Newton on theta and h's parameters."""
    def cost_at(value):
        basis = feedforward_basis(r, sp.sample_time, spec.bases,
                                  **{**shapes, name: value})
        return _ModelProblem(sp, f_target, basis, margin, weights, spec.bases).theta_and_h(
            theta, h)[2]
    return cost_at


def _fit_at(sp, f_target, r, weights, grid_points, phi_range, margin, spec,
            coulomb_velocity=COULOMB_VELOCITY, ripple_period=RIPPLE_PERIOD):
    """Fit one model class with its basis scales given."""
    basis = feedforward_basis(r, sp.sample_time, spec.bases, coulomb_velocity, ripple_period)
    prob = _ModelProblem(sp, f_target, basis, margin, weights, spec.bases)
    nb = len(basis)
    # Linear start: exact least squares.
    _, jac_lin, _ = prob.residual_and_jacobian(np.zeros(nb), make_nonlinearity('identity'))
    theta_lin, *_ = np.linalg.lstsq(-jac_lin, prob.target, rcond=None)
    identity = make_nonlinearity('identity')
    res_lin = prob.residual_and_jacobian(theta_lin, identity)[0]
    best = (float(res_lin @ res_lin), theta_lin, identity)
    grid = {}
    if spec.nonlinearity in ('atanh', 'algebraic'):
        best, grid = _fit_mu_family(prob, spec.nonlinearity, f_target, theta_lin, best,
                                    grid_points, phi_range)
    elif spec.nonlinearity == 'monotone':
        best = _fit_monotone(prob, spec, f_target, r, weights, theta_lin, best, grid_points,
                             phi_range, margin)
    cost_scaled, theta, h = best
    res, jmat, clipped = prob.residual_and_jacobian(theta, h)
    cost_scaled = float(res @ res)
    n_res = int(np.count_nonzero(weights)) if weights is not None else r.size
    dof = max(n_res - jmat.shape[1], 1)
    std = {}
    try:
        cov = np.linalg.inv(jmat.T @ jmat) * cost_scaled / dof
        std = {'theta': [math.sqrt(max(v, 0.0)) for v in np.diag(cov)[:nb]],
               **h.natural_std(cov[nb:, nb:])}
    except np.linalg.LinAlgError:
        pass
    energy = float(prob.target @ prob.target)
    return ModelFit(spec=spec, theta=np.asarray(theta, dtype=float), nonlinearity=h,
                    cost=cost_scaled / prob.scale ** 2, relative_cost=cost_scaled / energy,
                    std=std, clipped=clipped, grid=grid, ripple_period=ripple_period,
                    coulomb_velocity=coulomb_velocity)


def _fit_mu_family(prob, name, f_target, theta_lin, best, grid_points, phi_range):
    """Phi grid (warm-started Gauss-Newton on theta), then the refine on (theta, mu)."""
    family = make_nonlinearity(name)
    peak = _peak_of(f_target)
    phis = peak * np.geomspace(phi_range[1], phi_range[0], grid_points)
    costs = np.empty(grid_points)
    thetas = np.empty((grid_points, theta_lin.size))
    theta = theta_lin
    for i, phi in enumerate(phis):
        theta, costs[i] = prob.theta_for_h(theta, family.with_vector([1.0 / phi ** 2]))
        thetas[i] = theta
    k = int(np.argmin(costs))
    if best[0] <= costs[k]:
        start = (best[0], theta_lin, family.with_vector([0.0]))
    else:
        start = (float(costs[k]), thetas[k], family.with_vector([1.0 / phis[k] ** 2]))
    nb = theta_lin.size
    mu_hi = (1.0 / (0.05 * peak)) ** 2
    lower = np.concatenate([np.full(nb, -np.inf), [0.0]])
    upper = np.concatenate([np.full(nb, np.inf), [mu_hi]])
    theta, h = prob.refine(start[1], start[2], lower, upper)
    res = prob.residual_and_jacobian(theta, h)[0]
    cost = float(res @ res)
    out = (cost, theta, h) if cost <= start[0] else start  # never worse than the search
    grid = {'phi': phis.tolist(), 'cost': (costs / prob.scale ** 2).tolist()}
    return out, grid


def _fit_monotone(prob, spec, f_target, r, weights, theta_lin, best, grid_points, phi_range,
                  margin):
    """Fit from three starts: the identity and the atanh and algebraic fits on the knots."""
    starts = [(theta_lin, 0.0, 'identity')]
    for name in ('atanh', 'algebraic'):
        (_, theta, h), _ = _fit_mu_family(prob, name, f_target, theta_lin, best,
                                          grid_points, phi_range)
        starts.append((theta, h.mu, name))
    # Knots span the data: the largest |x| of the best start (the saturating fits shrink x).
    peaks = [_peak_of(feedforward_operator(th, prob.basis, prob.bases)) for th, _, _ in starts]
    peak = max(min(peaks), 1e-12)
    template = Monotone.spanning(peak * 1.02, spec.knots)
    lower_q, upper_q = template.bounds
    nb = theta_lin.size
    lower = np.concatenate([np.full(nb, -np.inf), lower_q])
    upper = np.concatenate([np.full(nb, np.inf), upper_q])
    out = None
    for theta, mu, name in starts:
        t = template.knots
        if name == 'atanh':
            q = -np.log1p(-np.minimum(mu * t * t, 0.999))
        elif name == 'algebraic':
            q = -1.5 * np.log1p(-np.minimum(mu * t * t, 0.999))
        else:
            q = np.zeros_like(t)
        h0 = template.with_vector(np.clip(q, lower_q, upper_q))
        theta0, _ = prob.theta_for_h(theta, h0)
        theta1, h1 = prob.refine(theta0, h0, lower, upper)
        res = prob.residual_and_jacobian(theta1, h1)[0]
        cost = float(res @ res)
        if out is None or cost < out[0]:
            out = (cost, theta1, h1)
    return out


#: Largest trust-region evaluations of the output-error fit (each a closed-loop trial).
SIMULATED_EVALUATIONS = 20

#: The output-error fit keeps v_s above the start's (the rows' estimate) over this factor.
VS_FACTOR = 3.0

#: Highest flexible mode of a simulated inverse with ``snap``, as a fraction of Nyquist.
MODE_LIMIT = 0.9

#: Largest ripple gain |c_s|, |c_c| of a simulated inverse (the model plant's a < 1).
RIPPLE_LIMIT = 0.5

#: The output-error fit keeps the ripple period within this factor of the rows' estimate.
PERIOD_FACTOR = 1.2

#: Largest share ``tau / c1`` of the first-order output dynamics a fitted current-loop lag
#: takes (the rest is the mode's damping ``2 zeta / w``, kept > 0).
LAG_LIMIT = 0.98

#: A fitted lag below this many samples is taken as none (its bandwidth would cost the
#: model plant's ripple integration sub-steps, ``plant_parameters.SUBSTEP_BANDWIDTH``, and
#: it acts within 5 % of a sample).
LEAST_LAG_SAMPLES = 0.05

#: Groups of shares ``tau / c1`` the fit of a lag is started from: the best start of each
#: group (one closed-loop simulation per share and v_s of VS_STARTS) starts a trust region,
#: and the lowest end is kept. The misfit has a local minimum at no lag: on a realtime trial
#: of the combined plant the best start (share 0, the rows' v_s 0.25 mm/s for 1 mm/s) ended
#: there at 25 x the noise, the best of the share 0.5 group at 0.87 x (session 10).
LAG_GROUPS = ((0.0, 0.25), (0.5, 0.7), (0.85, 0.95))

#: Factors of the rows' v_s the output-error fit of a lag is started from (each with the
#: shares of LAG_GROUPS); capped at the range's top.
VS_STARTS = (1.0, 2.0, 4.0)

#: Scaled residual per sample of a model plant outside what the core plant integrates
#: (the scaled residuals of a fit are those of ``SP_hat f_NOILC`` normalised to rms 1).
OUTSIDE_PENALTY = 1e3


def _fit_simulated(sp, f_target, r, spec, weights, grid_points, phi_range, margin, closed_loop,
                   start):
    """Output-error fit of a simulated-inverse model (see the module docstring)."""
    if closed_loop is None:
        raise ValueError(f'model {spec.name}: a simulated inverse is fitted through the '
                         'closed-loop model of the trials; none was given')
    if closed_loop.reference.shape != r.shape:
        raise ValueError(f'model {spec.name}: the closed-loop model has '
                         f'{closed_loop.reference.size} samples, the data {r.size}')
    estimate_vs = 'coulomb' in spec.bases and spec.coulomb_velocity == 0.0
    estimate_period = spec.ripple and spec.ripple_period == 0.0
    estimate_lag = spec.current_lag == 0.0
    origin = 'the given fit' if start is not None else 'the fit of the same bases as rows'
    if start is None:
        # The same bases as rows of the reference: theta, phi and v_s to start from.
        start = fit_model(sp, f_target, r, replace(spec, inverse='bases', current_lag=None),
                          weights, grid_points, phi_range, margin)
    theta0 = np.array(start.theta, dtype=float)
    phi0 = start.nonlinearity.parameters().get('phi') if spec.nonlinearity != 'identity' \
        else None
    peak = _peak_of(f_target)
    with_phi = spec.nonlinearity != 'identity'
    if with_phi and (phi0 is None or not math.isfinite(phi0)):
        phi0 = phi_range[1] * peak  # the start was at the linear limit
    vs0 = start.coulomb_velocity if 'coulomb' in spec.bases else COULOMB_VELOCITY
    vs_lo, vs_hi = SHAPE_RANGES['coulomb_velocity']
    vs0 = min(max(vs0, vs_lo), vs_hi)
    # Down to a factor of VS_FACTOR below the rows' estimate: a smaller v_s costs sub-steps
    # (the model plant integrates F_c / (m v_s)), and the rows find v_s to about 20 % on
    # friction alone. Up to the range's end: a larger one costs nothing, and with a lag,
    # a mode and a ripple besides the friction the rows found 0.25 mm/s for 1 mm/s.
    vs_lo = max(vs_lo, vs0 / VS_FACTOR)
    index = {b: i for i, b in enumerate(spec.bases)}
    theta0[index['acceleration']] = max(theta0[index['acceleration']], 1e-9)
    lower = np.full(theta0.size, -np.inf)
    upper = np.full(theta0.size, np.inf)
    lower[index['acceleration']] = 1e-3 * theta0[index['acceleration']]
    for name in ('velocity', 'coulomb', 'jerk'):
        if name in index:  # the model plant's damping, friction and lag are >= 0
            lower[index[name]] = 0.0
            theta0[index[name]] = max(theta0[index[name]], 0.0)
    for name in RIPPLE_BASES:
        if name in index:  # the model plant's ripple amplitude hypot(c_s, c_c) < 1
            lower[index[name]], upper[index[name]] = -RIPPLE_LIMIT, RIPPLE_LIMIT
            theta0[index[name]] = min(max(theta0[index[name]], -RIPPLE_LIMIT), RIPPLE_LIMIT)
    if 'snap' in index:
        # The model plant's mode 1 / sqrt(c2) below MODE_LIMIT x Nyquist, with room for m.
        w_max = 2.0 * math.pi * MODE_LIMIT * 0.5 / sp.sample_time
        lower[index['snap']] = 1.5 * theta0[index['acceleration']] / w_max ** 2
        theta0[index['snap']] = max(theta0[index['snap']], 2.0 * lower[index['snap']])
    p0, lo, hi = [theta0], [lower], [upper]
    if estimate_vs:
        p0.append([math.log(vs0)])
        lo.append([math.log(vs_lo)])
        hi.append([math.log(vs_hi)])
    period0 = start.ripple_period if spec.ripple_period == 0.0 else spec.ripple_period
    if estimate_period:
        p0.append([math.log(period0)])
        lo.append([math.log(period0 / PERIOD_FACTOR)])
        hi.append([math.log(period0 * PERIOD_FACTOR)])
    if estimate_lag:
        p0.append([0.0])  # replaced by the starts of LAG_GROUPS below
        lo.append([0.0])
        hi.append([LAG_LIMIT])
    if with_phi:
        phi_lo, phi_hi = phi_range[0] * peak, phi_range[1] * peak
        phi0 = min(max(phi0, phi_lo * 1.001), phi_hi)
        p0.append([math.log(phi0)])
        lo.append([math.log(phi_lo)])
        hi.append([math.log(phi_hi)])
    p0, lo, hi = np.concatenate(p0), np.concatenate(lo), np.concatenate(hi)
    nb = theta0.size
    select = np.ones(r.size, dtype=bool) if weights is None else weights > 0.0
    wsel = None if weights is None else np.sqrt(weights[select])
    sp_f = sp.apply(f_target)[select]
    energy = float(np.sum((sp_f if wsel is None else sp_f * wsel) ** 2))  # ||SP_hat f||^2
    scale = 1.0 / max(math.sqrt(energy / max(int(select.sum()), 1)), 1e-300)

    i_period = nb + int(estimate_vs)
    i_lag = i_period + int(estimate_period)

    def split(p):
        vs = math.exp(p[nb]) if estimate_vs else (spec.coulomb_velocity or vs0)
        period = math.exp(p[i_period]) if estimate_period else period0
        phi = math.exp(p[-1]) if with_phi else None
        lag = spec.current_lag or 0.0
        if estimate_lag:  # a share of c1 = theta_jerk / theta_acceleration
            lag = float(p[i_lag]) * theta_jerk(p[:nb]) / p[index['acceleration']]
            lag = lag if lag >= LEAST_LAG_SAMPLES * sp.sample_time else 0.0
        return p[:nb], vs, phi, period, lag

    def theta_jerk(theta):
        return max(float(theta[index['jerk']]), 0.0)

    def fun(p):
        theta, vs, phi, period, lag = split(p)
        try:
            e = closed_loop.misfit(f_target, theta, spec.bases, vs, phi,
                                   spec.nonlinearity, period, lag)[select]
        except ValueError:
            # A model plant the core cannot integrate (e.g. friction too stiff for its
            # sub-steps) or that has no such lag: a cost far above any trial's, so the
            # trust region steps back.
            return np.full(int(select.sum()), OUTSIDE_PENALTY)
        return e * scale if wsel is None else e * wsel * scale

    p0 = np.clip(p0, lo, hi)
    groups = [[p0]]
    given_lag = start.current_lag if origin == 'the given fit' and start.spec.simulated \
        else None
    if estimate_lag and given_lag is not None:
        # A given fit (cross-validation's folds start from the whole fit): its own lag.
        c1 = theta_jerk(theta0) / theta0[index['acceleration']]
        groups = [[_with(p0, i_lag, min(max(given_lag / c1, 0.0), LAG_LIMIT)
                         if c1 > 0.0 else 0.0)]]
    elif estimate_lag:
        # One local fit from the best start of each group of lag shares, v_s from the rows'
        # and larger (with a lag and a mode the rows err low): the misfit has minima at no
        # lag and at low v_s, and the best start is not the best end (LAG_GROUPS).
        vs_starts = [math.log(min(vs0 * k, vs_hi)) for k in VS_STARTS] if estimate_vs \
            else [None]
        groups = [[_with(p0, i_lag, share, nb, v) for v in vs_starts for share in group]
                  for group in LAG_GROUPS]
    sol = None
    for starts in groups:
        costs = []
        for p in starts:
            res = fun(p)
            costs.append(float(res @ res))
        x0 = starts[int(np.argmin(costs))]
        x_scale = np.maximum(np.abs(x0), 1e-6) * 1e-2
        if estimate_lag:
            x_scale[i_lag] = 1e-2  # a share, of order 1
        end = least_squares(fun, x0, bounds=(lo, hi), method='trf', x_scale=x_scale,
                            diff_step=1e-7, xtol=1e-12, ftol=1e-12, gtol=1e-12,
                            max_nfev=SIMULATED_EVALUATIONS)
        if sol is None or end.cost < sol.cost:
            sol = end
    theta, vs, phi, period, lag = split(sol.x)
    cost_scaled = float(sol.fun @ sol.fun)
    dof = max(int(select.sum()) - sol.x.size, 1)
    std = {}
    try:
        cov = np.linalg.inv(sol.jac.T @ sol.jac) * cost_scaled / dof
        sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
        std = {'theta': [float(v) for v in sd[:nb]]}
        if estimate_vs:
            std['coulomb_velocity'] = float(vs * sd[nb])
        if estimate_period:
            std['ripple_period'] = float(period * sd[i_period])
        if estimate_lag:  # with c1 as fitted
            std['current_lag'] = float(theta_jerk(theta) / theta[index['acceleration']]
                                       * sd[i_lag])
        if with_phi:
            std['phi'] = float(phi * sd[-1])
    except np.linalg.LinAlgError:
        pass
    h = make_nonlinearity(spec.nonlinearity, {'phi': phi} if with_phi else None)
    _, clipped = h(simulated_inverse(r, sp.sample_time, theta, spec.bases, vs, period),
                   margin)
    cost = cost_scaled / scale ** 2
    return ModelFit(spec=spec, theta=np.asarray(theta, dtype=float), nonlinearity=h,
                    cost=cost, relative_cost=cost / max(energy, 1e-300),
                    std=std, clipped=int(clipped), coulomb_velocity=float(vs),
                    ripple_period=float(period), current_lag=float(lag),
                    grid={'evaluations': int(sol.nfev), 'start': origin,
                          'trust_regions': len(groups)})


def _with(p, i, value, j=None, other=None):
    """Return a copy of the parameter vector p with p[i] = value (and p[j] = other)."""
    out = np.array(p, dtype=float)
    out[i] = value
    if other is not None:
        out[j] = other
    return out


def predicted_error(fit, sp, f_target, r, closed_loop=None, margin=DOMAIN_MARGIN):
    """
    Return the tracking error the fit predicts for its feedforward, relative to f_NOILC's.

    Parameters
    ----------
    fit : ModelFit
        A fitted model.
    sp : wirebonder_ff.core.sensitivity.ProcessSensitivity
        The model SP_hat.
    f_target : numpy.ndarray
        f_NOILC [A].
    r : numpy.ndarray
        The reference the fit was made on (previewed) [m].
    closed_loop : wirebonder_ff.core.closed_loop_model.ClosedLoopModel, optional
        Required for a ``simulated`` model.
    margin : float
        Domain guard margin.

    Returns
    -------
    numpy.ndarray
        ``SP_hat (f_NOILC - f)`` for a model of rows; for a ``simulated`` model the
        misfit of its closed loop driven by f_NOILC, simulated minus measured error
        (what it fits, :meth:`~.closed_loop_model.ClosedLoopModel.misfit`) [m],
        shape ``(N,)``. A window of it is the held-out cost of cross-validation.

    """
    if fit.spec.simulated:
        if closed_loop is None:
            raise ValueError(f'model {fit.spec.name}: its predicted error needs the '
                             'closed-loop model')
        phi = fit.nonlinearity.parameters().get('phi')
        return closed_loop.misfit(f_target, fit.theta, fit.spec.bases, fit.coulomb_velocity,
                                  phi, fit.spec.nonlinearity, fit.ripple_period,
                                  fit.current_lag)
    f, _ = fit.feedforward(r, sp.sample_time, margin)
    return sp.apply(np.asarray(f_target, dtype=float) - f)
