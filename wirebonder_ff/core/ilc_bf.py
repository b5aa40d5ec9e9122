"""
ILC with basis functions (paper section 4.5; van de Wijdeven and Bosgra, 2010).

The feedforward of one reference is parameterised, ``f = Psi(r) theta`` (the
pre-existing linear case) or ``f = h(Psi(r) theta, phi)`` with phi fixed (the
developed case). theta is learned over trials with the norm-optimal update

    theta_{j+1} = argmin ||e_j - SP_hat Psi (theta_{j+1} - theta_j)||^2
                  + w ||theta_{j+1} - theta_j||^2,

``w = w_relative * sigma_max(SP_hat Psi)^2``. In the developed case the update
acts on the virtual input ``x = Psi theta`` (the input of h), where the
compensated plant ``P g(h(x))`` is close to linear, so the same linear model
serves both cases. The same holds for any fixed nonlinearity of
:mod:`wirebonder_ff.core.nonlinearity` (atanh, algebraic, monotone) and any
basis selection of :func:`~wirebonder_ff.core.bases.feedforward_basis`: the
runner applies ``h`` (e.g. with
:func:`~wirebonder_ff.core.feedforward_models.model_feedforward`), the update
only needs ``SP_hat Psi``. For a simulated inverse
(:mod:`wirebonder_ff.core.simulated_inverse`) x is not linear in theta and
``Psi`` is its Jacobian ``dx / dtheta`` at the first theta (as for the ripple
rows).
"""

from dataclasses import dataclass, field
import math

import numpy as np

from .bases import (COULOMB_VELOCITY, DEFAULT_BASES, feedforward_basis, operator_jacobian,
                    RIPPLE_BASES, RIPPLE_PERIOD)
from .simulated_inverse import admissible_gains, check_inverse_bases, inverse_jacobian

__all__ = ['BasisIlc', 'IlcBfResult', 'run_ilc_bf']


class BasisIlc:
    """
    The ILC-BF learning operator for one reference.

    Parameters
    ----------
    sp : wirebonder_ff.core.sensitivity.ProcessSensitivity
        The model SP_hat.
    r : numpy.ndarray
        Reference [m], shape ``(N,)``.
    w_relative : float
        Robustness weight relative to ``sigma_max(SP_hat Psi)^2``, >= 0.
    gain : float
        Learning gain in (0, 1].
    bases : sequence of str
        Basis names (one theta per basis); default the paper's.
    coulomb_velocity : float
        Smoothing velocity of the ``coulomb`` basis [m/s].
    ripple_period : float
        Period of the ripple bases [m].
    theta0 : array_like, optional
        With ripple bases (whose gains divide the others, so x is not linear in
        theta) or a simulated inverse the update uses the Jacobian ``dx / dtheta``
        at ``theta0``.
    inverse : str
        ``bases`` or ``simulated`` (x the simulated inverse of the rigid body
        with Coulomb friction).

    """

    def __init__(self, sp, r, w_relative=1e-8, gain=1.0, bases=DEFAULT_BASES,
                 coulomb_velocity=COULOMB_VELOCITY, ripple_period=RIPPLE_PERIOD, theta0=None,
                 inverse='bases'):
        if not (w_relative >= 0.0 and math.isfinite(w_relative)):
            raise ValueError(f'w_relative = {w_relative!r} must be finite and >= 0')
        if not (0.0 < gain <= 1.0):
            raise ValueError(f'gain = {gain!r} must be in (0, 1]')
        if inverse == 'simulated':
            if theta0 is None:
                raise ValueError('ILC-BF of a simulated inverse needs theta0 (its Jacobian)')
            self.basis = inverse_jacobian(r, sp.sample_time, theta0, bases,
                                          coulomb_velocity, ripple_period)[1]
        else:
            self.basis = feedforward_basis(r, sp.sample_time, bases, coulomb_velocity,
                                           ripple_period)
        if inverse == 'bases' and any(b in RIPPLE_BASES for b in bases):
            if theta0 is None:
                raise ValueError('ILC-BF with ripple bases needs theta0 (its Jacobian)')
            self.basis = operator_jacobian(theta0, self.basis, tuple(bases))[1]
        phi = sp.apply(self.basis).T  # (N, n): SP_hat Psi
        gram = phi.T @ phi
        w = w_relative * float(np.linalg.eigvalsh(gram)[-1])
        self._learn = gain * np.linalg.solve(gram + w * np.eye(len(self.basis)),
                                             phi.T)  # (n, N)

    def update(self, theta, error):
        """
        One trial update.

        Parameters
        ----------
        theta : array_like
            ``theta_j``, one value per basis (``[A s/m, A s^2/m]`` for the paper's).
        error : numpy.ndarray
            Measured error e_j [m], shape ``(N,)``.

        Returns
        -------
        numpy.ndarray
            ``theta_{j+1}``.

        """
        e = np.asarray(error, dtype=float)
        if e.shape != (self._learn.shape[1],) or not np.all(np.isfinite(e)):
            raise ValueError('the error must be finite and as long as the reference')
        theta = np.asarray(theta, dtype=float)
        if theta.shape != (self._learn.shape[0],):
            raise ValueError(f'theta has {theta.size} values, the basis {self._learn.shape[0]}')
        return theta + self._learn @ e


@dataclass
class IlcBfResult:
    """
    Trials of ILC-BF on one reference.

    Attributes
    ----------
    theta : numpy.ndarray
        Final theta, after the last update.
    thetas : list of list of float
        theta used in each trial.
    rms_error : list of float
        Rms error of each trial [m].
    phi : float
        Fixed saturation parameter (``inf`` for the linear case).
    bases : tuple of str
        The basis theta belongs to.
    nonlinearity : dict
        The fixed nonlinearity, ``{'name': ..., **parameters}`` (empty: the
        paper's, given by ``phi``).

    """

    theta: np.ndarray
    thetas: list = field(default_factory=list)
    rms_error: list = field(default_factory=list)
    phi: float = math.inf
    bases: tuple = DEFAULT_BASES
    nonlinearity: dict = field(default_factory=dict)


def run_ilc_bf(runner, sp, r, theta0, trials, phi=math.inf, w_relative=1e-8, gain=1.0,
               progress=None, bases=DEFAULT_BASES, nonlinearity=None,
               coulomb_velocity=COULOMB_VELOCITY, ripple_period=RIPPLE_PERIOD, inverse='bases'):
    """
    Learn theta over trials with a trial runner.

    Parameters
    ----------
    runner : callable
        ``runner(theta) -> TrialRecord``: one trial with feedforward
        ``h(Psi(r) theta, phi)`` (``Psi(r) theta`` for ``phi = inf``).
    sp : wirebonder_ff.core.sensitivity.ProcessSensitivity
        The model SP_hat.
    r : numpy.ndarray
        Reference of the trials [m].
    theta0 : array_like
        Initial theta.
    trials : int
        Number of trials (>= 1); the last trial measures the final theta's
        predecessor, the update after it gives ``theta``.
    phi : float
        Fixed saturation parameter [A].
    w_relative, gain : float
        See :class:`BasisIlc`.
    progress : callable, optional
        ``progress(trial_index, theta, record)`` after every trial.
    bases : sequence of str
        Basis of theta (the runner must use the same).
    nonlinearity : Nonlinearity, optional
        The fixed h the runner applies (any of
        :mod:`wirebonder_ff.core.nonlinearity`), recorded in the result; the
        update does not depend on it (see the module docstring).
    coulomb_velocity : float
        Smoothing velocity of the ``coulomb`` basis [m/s].
    ripple_period : float
        Period of the ripple bases [m].
    inverse : str
        ``bases`` or ``simulated`` (see :class:`BasisIlc`); a simulated model's
        updates are projected onto its admissible gains
        (:func:`~wirebonder_ff.core.simulated_inverse.admissible_gains`, the
        acceleration gain kept above 1e-3 of its start).

    Returns
    -------
    IlcBfResult
        The learning history.

    """
    learner = BasisIlc(sp, r, w_relative, gain, bases, coulomb_velocity, ripple_period,
                       theta0, inverse)
    theta = np.asarray(theta0, dtype=float)
    if inverse == 'simulated':
        least_mass = 1e-3 * check_inverse_bases(bases, theta)[1]
    described = {}
    if nonlinearity is not None:
        described = {'name': nonlinearity.name, **nonlinearity.parameters()}
    result = IlcBfResult(theta=theta, phi=phi, bases=tuple(bases), nonlinearity=described)
    for j in range(int(trials)):
        rec = runner(theta)
        result.thetas.append([float(v) for v in theta])
        result.rms_error.append(rec.rms_error)
        if progress is not None:
            progress(j, theta, rec)
        theta = learner.update(theta, rec.e)
        if inverse == 'simulated':
            theta = admissible_gains(bases, theta, least_mass)
    result.theta = theta
    return result
