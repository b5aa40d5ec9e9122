"""
The feedforward of a trial: its specification and its signal.

A :class:`FeedforwardSpec` says what feedforward a trial uses (none, the linear
``Psi(r) theta``, the Wiener ``h(Psi(r) theta)`` or a learned signal);
:func:`compute_feedforward` turns it into the signal f [A] of a reference, once
per trial, at the trial boundary. The basis ``Psi`` (``bases``) and the
nonlinearity ``h`` (``nonlinearity`` with ``phi`` or ``knots``/``log_slopes``)
are those of :mod:`wirebonder_ff.core.feedforward_models`; the defaults are the
paper's ``[velocity, acceleration]`` and ``phi atanh(. / phi)``, computed as
before (:func:`~wirebonder_ff.core.wiener.wiener_feedforward`). With
``inverse`` ``simulated`` the input of h is the simulated inverse of the rigid
body with Coulomb friction (:mod:`wirebonder_ff.core.simulated_inverse`, a
Python loop over the samples: about 10 ms for a 0.7 s task at 2 kHz, at the
trial boundary) instead of ``Psi(r) theta``.
"""

from dataclasses import dataclass
import math

import numpy as np

from .bases import (COULOMB_VELOCITY, DEFAULT_BASES, feedforward_basis, feedforward_operator,
                    RIPPLE_BASES, RIPPLE_PERIOD, validate_bases)
from .nonlinearity import make_nonlinearity
from .simulated_inverse import check_inverse_bases, INVERSES, simulated_inverse
from .wiener import wiener_feedforward

__all__ = ['FEEDFORWARD_MODES', 'FEEDFORWARD_NONLINEARITIES', 'FEEDFORWARD_INVERSES',
           'FeedforwardSpec', 'MAX_PREVIEW', 'MAX_REFINE_ITERATIONS', 'check_feedforward_fields',
           'preview', 'compute_feedforward']

FEEDFORWARD_MODES = ('none', 'linear', 'wiener', 'ilc')
#: Values of ``feedforward.nonlinearity`` (the h of mode ``wiener``).
FEEDFORWARD_NONLINEARITIES = ('atanh', 'algebraic', 'monotone')
#: Values of ``feedforward.inverse``: x = Psi(r) theta (``bases``) or the simulated inverse.
FEEDFORWARD_INVERSES = INVERSES
#: Largest ``feedforward.preview_samples`` [samples].
MAX_PREVIEW = 100

#: Most NOILC iterations of a simulated inverse on its model plant
#: (``feedforward.refine_iterations``, :mod:`~wirebonder_ff.core.refined_inverse`).
MAX_REFINE_ITERATIONS = 50


def _floats(values):
    return tuple(float(v) for v in values)


def check_feedforward_fields(mode='none', theta=(0.0, 0.0), phi=10.0, bases=DEFAULT_BASES,
                             nonlinearity='atanh', knots=(1.0,), log_slopes=(0.0,),
                             coulomb_velocity=COULOMB_VELOCITY, preview_samples=0,
                             ripple_period=RIPPLE_PERIOD, inverse='bases', current_lag=0.0,
                             refine_iterations=0):
    """
    Validate every feedforward field on its own (not their lengths against each other).

    ``ros2 param set`` changes one parameter at a time, so the controller checks
    each change with this and the lengths (theta per basis, a log-slope per knot)
    when a trial starts (:class:`FeedforwardSpec`).

    Raises
    ------
    ValueError
        Naming the parameter, the value and what is allowed.

    """
    if mode not in FEEDFORWARD_MODES:
        raise ValueError(f'feedforward.mode = {mode!r} must be one of '
                         f'{", ".join(FEEDFORWARD_MODES)}')
    theta = _floats(theta)
    if not theta or not all(math.isfinite(v) for v in theta):
        raise ValueError(f'feedforward.theta = {list(theta)} must be finite values, one per '
                         'basis')
    if not (math.isfinite(phi) and phi > 0.0):
        raise ValueError(f'feedforward.phi = {phi!r} must be finite and > 0')
    validate_bases(bases)
    if nonlinearity not in FEEDFORWARD_NONLINEARITIES:
        raise ValueError(f'feedforward.nonlinearity = {nonlinearity!r} must be one of '
                         f'{", ".join(FEEDFORWARD_NONLINEARITIES)}')
    knots = np.asarray(_floats(knots))
    if knots.size < 1 or not np.all(np.isfinite(knots)) or knots[0] <= 0.0 \
            or np.any(np.diff(knots) <= 0.0):
        raise ValueError(f'feedforward.knots = {knots.tolist()} must be finite, > 0 and '
                         'strictly increasing [A]')
    if not log_slopes or not all(math.isfinite(v) for v in _floats(log_slopes)):
        raise ValueError(f'feedforward.log_slopes = {list(log_slopes)} must be finite')
    if not (math.isfinite(coulomb_velocity) and coulomb_velocity > 0.0):
        raise ValueError(f'feedforward.coulomb_velocity = {coulomb_velocity!r} must be '
                         'finite and > 0')
    if not (math.isfinite(ripple_period) and ripple_period > 0.0):
        raise ValueError(f'feedforward.ripple_period = {ripple_period!r} must be finite and '
                         '> 0 [m]')
    if isinstance(preview_samples, bool) or int(preview_samples) != preview_samples \
            or not 0 <= preview_samples <= MAX_PREVIEW:
        raise ValueError(f'feedforward.preview_samples = {preview_samples!r} must be an '
                         f'integer in 0 .. {MAX_PREVIEW}')
    if inverse not in FEEDFORWARD_INVERSES:
        raise ValueError(f'feedforward.inverse = {inverse!r} must be one of '
                         f'{", ".join(FEEDFORWARD_INVERSES)}')
    if isinstance(current_lag, bool) or not isinstance(current_lag, (int, float)) or \
            not (math.isfinite(current_lag) and current_lag >= 0.0):
        raise ValueError(f'feedforward.current_lag = {current_lag!r} must be finite and >= 0 '
                         '[s]')
    if isinstance(refine_iterations, bool) or int(refine_iterations) != refine_iterations \
            or not 0 <= refine_iterations <= MAX_REFINE_ITERATIONS:
        raise ValueError(f'feedforward.refine_iterations = {refine_iterations!r} must be an '
                         f'integer in 0 .. {MAX_REFINE_ITERATIONS}')


@dataclass(frozen=True)
class FeedforwardSpec:
    """
    What feedforward a trial uses.

    Attributes
    ----------
    mode : str
        ``none`` | ``linear`` (``Psi(r) theta``) | ``wiener`` (``h(Psi(r) theta)``) |
        ``ilc`` (a learned signal).
    theta : tuple of float
        One gain per basis; ``(theta1, theta2)`` [A s/m, A s^2/m] for the paper's.
    phi : float
        Saturation parameter [A] of ``atanh`` and ``algebraic``.
    signal : tuple of float
        The learned f [A] for ``ilc``, one value per trial sample.
    bases : tuple of str
        Basis names (:data:`~wirebonder_ff.core.bases.BASES`).
    nonlinearity : str
        h of mode ``wiener``: ``atanh`` | ``algebraic`` | ``monotone``.
    knots, log_slopes : tuple of float
        The ``monotone`` h (:class:`~wirebonder_ff.core.nonlinearity.Monotone`):
        knots [A] and log-slopes [-], as many of each.
    coulomb_velocity : float
        Smoothing velocity of the ``coulomb`` basis [m/s].
    preview_samples : int
        Preview of ``linear`` and ``wiener`` beyond the loop delay [samples]:
        the drive's own input delay (``model.delay_samples``, identified), so
        that ``F(theta)`` acts on ``r[k + d + preview_samples]``.
    ripple_period : float
        Period of the ``ripple_sin`` / ``ripple_cos`` bases [m].
    inverse : str
        ``bases`` (x = ``Psi(r) theta``) or ``simulated`` (x the simulated inverse
        of the rigid body with Coulomb friction: bases from velocity,
        acceleration, coulomb with acceleration, ``theta_m > 0``, ``theta_c >= 0``,
        h atanh or algebraic, or mode linear).
    current_lag : float
        A ``simulated`` inverse's model plant has a current-loop lag of this
        time constant besides the mode of its jerk and snap gains [s]; 0: none
        (:func:`~wirebonder_ff.core.closed_loop_model.split_dynamics`).
    refine_iterations : int
        A ``simulated`` inverse is refined by this many NOILC iterations on its
        model plant in the controller's loop
        (:func:`~wirebonder_ff.core.refined_inverse.refined_inverse`); 0: the
        first-order inverse itself.

    """

    mode: str = 'none'
    theta: tuple = (0.0, 0.0)
    phi: float = 10.0
    signal: tuple = ()
    bases: tuple = DEFAULT_BASES
    nonlinearity: str = 'atanh'
    knots: tuple = (1.0,)
    log_slopes: tuple = (0.0,)
    coulomb_velocity: float = COULOMB_VELOCITY
    preview_samples: int = 0
    ripple_period: float = RIPPLE_PERIOD
    inverse: str = 'bases'
    current_lag: float = 0.0
    refine_iterations: int = 0

    def __post_init__(self):
        """Validate; raise ``ValueError`` naming the bad field."""
        check_feedforward_fields(self.mode, self.theta, self.phi, self.bases,
                                 self.nonlinearity, self.knots, self.log_slopes,
                                 self.coulomb_velocity, self.preview_samples,
                                 self.ripple_period, self.inverse, self.current_lag,
                                 self.refine_iterations)
        object.__setattr__(self, 'preview_samples', int(self.preview_samples))
        object.__setattr__(self, 'refine_iterations', int(self.refine_iterations))
        object.__setattr__(self, 'current_lag', float(self.current_lag))
        for name in ('theta', 'knots', 'log_slopes'):
            object.__setattr__(self, name, _floats(getattr(self, name)))
        object.__setattr__(self, 'bases', validate_bases(self.bases))
        if len(self.theta) != len(self.bases):
            raise ValueError(f'feedforward.theta = {list(self.theta)} has {len(self.theta)} '
                             'values but '
                             f'feedforward.bases {len(self.bases)} ({", ".join(self.bases)}): '
                             'one theta per basis')
        if self.nonlinearity == 'monotone' and len(self.log_slopes) != len(self.knots):
            raise ValueError(f'feedforward.log_slopes has {len(self.log_slopes)} values but '
                             f'feedforward.knots {len(self.knots)}: one per knot')
        if self.inverse == 'simulated' and self.mode in ('linear', 'wiener'):
            check_inverse_bases(self.bases, self.theta)
            if self.mode == 'wiener' and self.nonlinearity == 'monotone':
                raise ValueError('feedforward.inverse simulated needs feedforward.nonlinearity '
                                 'atanh or algebraic (or mode linear), not monotone')
            if self.current_lag > 0.0 and not ('jerk' in self.bases and 'snap' in self.bases):
                raise ValueError('feedforward.current_lag > 0 needs jerk and snap in '
                                 'feedforward.bases (the lag is split off their dynamics)')

    def h(self):
        """Return the :class:`~wirebonder_ff.core.nonlinearity.Nonlinearity` of ``wiener``."""
        if self.nonlinearity == 'monotone':
            return make_nonlinearity('monotone', {'knots': self.knots,
                                                  'log_slopes': self.log_slopes})
        return make_nonlinearity(self.nonlinearity, {'phi': self.phi})


def preview(r, delay_samples):
    """
    Advance a reference by the loop delay: ``r[k + d]``, the last value held.

    The servo applies the command of sample k over ``[t_k+d, t_k+d+1]``
    (``servo.delay_samples`` = d), so a model feedforward ``F(theta) r`` is
    computed from the reference d samples ahead; without it the best theta
    of a delayed loop is biased (about 1 % in theta2 at d = 1, 2 kHz).

    Parameters
    ----------
    r : numpy.ndarray
        Reference [m], shape ``(N,)``.
    delay_samples : int
        d >= 0.

    Returns
    -------
    numpy.ndarray
        ``r`` itself for d = 0, else a new array.

    """
    d = int(delay_samples)
    r = np.asarray(r, dtype=float)
    if d <= 0 or r.size == 0:
        return r
    out = np.empty_like(r)
    m = max(r.size - d, 0)
    out[:m] = r[d:d + m]
    out[m:] = r[-1]
    return out


def compute_feedforward(spec, r, sample_time, delay_samples=0, gains=None, u_max=math.inf):
    """
    Compute the feedforward signal of a trial.

    Parameters
    ----------
    spec : FeedforwardSpec
        Mode and parameters.
    r : numpy.ndarray
        Reference [m], shape ``(N,)``.
    sample_time : float
        Ts [s].
    delay_samples : int
        The loop delay d: ``linear`` and ``wiener`` act on :func:`preview`
        ``(r, d + spec.preview_samples)``; a learned ``ilc`` signal is taken
        as it is (NOILC learns it through a model that includes the delay).
    gains : wirebonder_ff.core.feedback.PidGains, optional
        The feedback gains of the loop the trial runs in: needed by a
        ``simulated`` inverse with ``refine_iterations`` > 0 (its model loop).
    u_max : float
        The loop's current limit [A] (the model loop's, likewise).

    Returns
    -------
    f : numpy.ndarray
        Feedforward [A], shape ``(N,)``, finite.
    clipped : int
        Samples clipped by the domain guard of h (``wiener``).

    """
    n = len(r)
    if spec.mode == 'none':
        return np.zeros(n), 0
    if spec.mode == 'ilc':
        f = np.asarray(spec.signal, dtype=float)
        if f.shape != (n,):
            raise ValueError(f'feedforward.signal has {f.size} samples, the task {n}')
        if not np.all(np.isfinite(f)):
            raise ValueError('feedforward.signal must be finite')
        return f.copy(), 0
    ahead = preview(r, delay_samples + spec.preview_samples)
    if spec.inverse == 'simulated':  # refined on its model loop when refine_iterations > 0
        x = simulated_inverse(ahead, sample_time, spec.theta, spec.bases, spec.coulomb_velocity,
                              spec.ripple_period)
        f, clipped = (x, 0) if spec.mode == 'linear' else spec.h()(x)
        if spec.refine_iterations == 0:
            return f, clipped
        if gains is None:
            raise ValueError('feedforward.refine_iterations > 0 needs the feedback gains of '
                             'the loop (the model loop of the refinement)')
        # Imported here: the model loop (closed_loop_model) runs trials (trials), which
        # import this module.
        from .refined_inverse import refine_feedforward
        return refine_feedforward(spec, f, r, sample_time, gains, delay_samples, u_max)[0], \
            clipped
    basis = feedforward_basis(ahead, sample_time, spec.bases, spec.coulomb_velocity,
                              spec.ripple_period)
    if spec.mode == 'linear':
        return feedforward_operator(spec.theta, basis, spec.bases), 0
    if spec.nonlinearity == 'atanh' and not any(b in RIPPLE_BASES for b in spec.bases):
        return wiener_feedforward(spec.theta, spec.phi, basis)  # the paper's, as it always was
    return spec.h()(feedforward_operator(spec.theta, basis, spec.bases))
