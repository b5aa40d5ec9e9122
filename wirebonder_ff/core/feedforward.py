"""
The feedforward of a trial: its specification and its signal.

A :class:`FeedforwardSpec` says what feedforward a trial uses (none, the linear
``F(theta) r``, the Wiener ``h(F(theta) r, phi)`` or a learned signal);
:func:`compute_feedforward` turns it into the signal f [A] of a reference, once
per trial, at the trial boundary.
"""

from dataclasses import dataclass
import math

import numpy as np

from .wiener import feedforward_basis, feedforward_operator, wiener_feedforward

__all__ = ['FEEDFORWARD_MODES', 'FeedforwardSpec', 'preview', 'compute_feedforward']

FEEDFORWARD_MODES = ('none', 'linear', 'wiener', 'ilc')


@dataclass(frozen=True)
class FeedforwardSpec:
    """
    What feedforward a trial uses.

    Attributes
    ----------
    mode : str
        ``none`` | ``linear`` (``F(theta) r``) | ``wiener`` (``h(F(theta) r, phi)``) |
        ``ilc`` (a learned signal).
    theta : tuple of float
        ``(theta1, theta2)`` [A s/m, A s^2/m].
    phi : float
        Saturation parameter [A] for ``wiener``.
    signal : tuple of float
        The learned f [A] for ``ilc``, one value per trial sample.

    """

    mode: str = 'none'
    theta: tuple = (0.0, 0.0)
    phi: float = 10.0
    signal: tuple = ()

    def __post_init__(self):
        """Validate; raise ``ValueError`` naming the bad field."""
        if self.mode not in FEEDFORWARD_MODES:
            raise ValueError(f'feedforward.mode = {self.mode!r} must be one of '
                             f'{", ".join(FEEDFORWARD_MODES)}')
        theta = tuple(float(v) for v in self.theta)
        if len(theta) != 2 or not all(math.isfinite(v) for v in theta):
            raise ValueError(f'feedforward.theta = {list(self.theta)} must be 2 finite values')
        object.__setattr__(self, 'theta', theta)
        if not (math.isfinite(self.phi) and self.phi > 0.0):
            raise ValueError(f'feedforward.phi = {self.phi!r} must be finite and > 0')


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


def compute_feedforward(spec, r, sample_time, delay_samples=0):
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
        ``(r, d)``; a learned ``ilc`` signal is taken as it is (NOILC learns
        it through a model that includes the delay).

    Returns
    -------
    f : numpy.ndarray
        Feedforward [A], shape ``(N,)``, finite.
    clipped : int
        Samples clipped by the atanh domain guard (``wiener``).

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
    basis = feedforward_basis(preview(r, delay_samples), sample_time)
    if spec.mode == 'linear':
        return feedforward_operator(spec.theta, basis), 0
    return wiener_feedforward(spec.theta, spec.phi, basis)
