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
serves both cases.
"""

import math
from dataclasses import dataclass, field

import numpy as np

from .wiener import feedforward_basis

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

    """

    def __init__(self, sp, r, w_relative=1e-8, gain=1.0):
        if not (w_relative >= 0.0 and math.isfinite(w_relative)):
            raise ValueError(f'w_relative = {w_relative!r} must be finite and >= 0')
        if not (0.0 < gain <= 1.0):
            raise ValueError(f'gain = {gain!r} must be in (0, 1]')
        self.basis = feedforward_basis(r, sp.sample_time)
        phi = sp.apply(self.basis).T  # (N, 2): SP_hat Psi
        gram = phi.T @ phi
        w = w_relative * float(np.linalg.eigvalsh(gram)[-1])
        self._learn = gain * np.linalg.solve(gram + w * np.eye(2), phi.T)  # (2, N)

    def update(self, theta, error):
        """
        One trial update.

        Parameters
        ----------
        theta : array_like
            ``theta_j`` [A s/m, A s^2/m].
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
        return np.asarray(theta, dtype=float) + self._learn @ e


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

    """

    theta: np.ndarray
    thetas: list = field(default_factory=list)
    rms_error: list = field(default_factory=list)
    phi: float = math.inf


def run_ilc_bf(runner, sp, r, theta0, trials, phi=math.inf, w_relative=1e-8, gain=1.0,
               progress=None):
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

    Returns
    -------
    IlcBfResult
        The learning history.

    """
    learner = BasisIlc(sp, r, w_relative, gain)
    theta = np.asarray(theta0, dtype=float)
    result = IlcBfResult(theta=theta, phi=phi)
    for j in range(int(trials)):
        rec = runner(theta)
        result.thetas.append([float(v) for v in theta])
        result.rms_error.append(rec.rms_error)
        if progress is not None:
            progress(j, theta, rec)
        theta = learner.update(theta, rec.e)
    result.theta = theta
    return result
