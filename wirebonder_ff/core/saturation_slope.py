"""
The saturation's incremental gain along a trial, estimated from the trial itself.

The plant is Hammerstein: the current command u passes the saturation ``x = g(u)``
before the linear dynamics (paper eq. 13). Near a trial, a change of f acts through
the slope ``g'(u_k)`` at every sample, *inside* the feedback loop
(``u = C e + f``): the change of the error is ``-P (I + G' C P)^-1 G' df`` with
``G' = diag(g'(u_k))``, not ``-SP df``. At the peaks of a deep saturation the
slope is 0.6 (tanh at ``u / i_max = 0.75``), and NOILC through the linear SP_hat
removes only about 60 % of the error there per trial; within the feedback's
bandwidth the loop makes up for the slope, above it it does not, so scaling the
update by ``1 / g'`` overshoots (measured: worse than not scaling).

:func:`estimate_slope` fits ``g`` to one trial record by the force balance
(equation error) over all samples::

    (m/Kf) a + (d/Kf) v = c0 u + c1 u w^2 + c2 u w^4 - (F_c/Kf) tanh(v / v_s) - b

``w = u / max|u|``, m/Kf and d/Kf those of the nominal model, ``a`` and ``v`` from the
low-passed encoder reading, u delayed by the loop and drive delays and low-passed
alike (:func:`~.friction.estimate_friction` treats the signals the same way, and
keeps to small commands because there it assumes a linear saturation). The slope
``g'(u) = c0 + 3 c1 w^2 + 5 c2 w^4`` is normalised by ``c0``: the small-signal gain
stays the identified model's; only the shape comes from the fit. The learner then
solves NOILC through the closed loop with the slope at every sample (the
time-varying model of :class:`~.friction.FrictionNoilc`).
"""

from dataclasses import dataclass

import numpy as np

from .friction import check_cutoff, force_balance_signals

__all__ = ['SlopeEstimate', 'estimate_slope', 'SLOPE_SIGNIFICANT', 'SLOPE_MIN', 'SLOPE_MAX']

#: The slope model is used when the least slope of a trial is below ``1 - this``.
SLOPE_SIGNIFICANT = 0.03
#: Bounds of the slope [-]: a saturation flattens (< 1) and keeps its sign; a fit
#: outside is clipped (it is evaluated only at the commands it was fitted on).
SLOPE_MIN = 0.2
SLOPE_MAX = 1.05
_EDGE = 20  # samples at either end left out (filter transients)


@dataclass(frozen=True)
class SlopeEstimate:
    """
    The saturation's shape fitted to one trial.

    Attributes
    ----------
    coefficients : tuple of float
        ``(c0, c1, c2)`` of ``g(u) = u (c0 + c1 w^2 + c2 w^4)``, ``w = u / peak_command``
        [-].
    peak_command : float
        max|u| of the trial [A].
    samples : int
        Samples in the fit.

    """

    coefficients: tuple
    peak_command: float
    samples: int

    def slope(self, u):
        """
        Return ``g'(u) / c0``, clipped to ``[SLOPE_MIN, SLOPE_MAX]``.

        Parameters
        ----------
        u : numpy.ndarray
            Current command [A].

        Returns
        -------
        numpy.ndarray
            The incremental gain [-], same shape.

        """
        c0, c1, c2 = self.coefficients
        w2 = (np.asarray(u, dtype=float) / self.peak_command) ** 2
        return np.clip((c0 + 3.0 * c1 * w2 + 5.0 * c2 * w2 * w2) / c0, SLOPE_MIN, SLOPE_MAX)

    @property
    def least_slope(self):
        """Return the least slope over ``|u| <= peak_command`` [-]."""
        return float(np.min(self.slope(np.linspace(0.0, self.peak_command, 65))))

    @property
    def significant(self):
        """Tell whether the least slope is below ``1 - SLOPE_SIGNIFICANT``."""
        return self.least_slope < 1.0 - SLOPE_SIGNIFICANT

    def as_dict(self):
        """Return the estimate as plain values (replies, diagnostics)."""
        return {'coefficients': [float(c) for c in self.coefficients],
                'peak_command': float(self.peak_command),
                'least_slope': self.least_slope, 'significant': bool(self.significant),
                'samples': int(self.samples)}


def estimate_slope(y, u_applied, sample_time, delay_samples, cutoff, mass_over_kf,
                   damping_over_kf, smoothing_velocity=1e-3, lost_at=()):
    """
    Fit the saturation's shape to one trial by the force balance.

    Parameters
    ----------
    y, u_applied : numpy.ndarray
        Encoder reading [m] and applied command [A] of the trial, shape ``(N,)``.
    sample_time : float
        Ts [s].
    delay_samples : int
        Loop delay plus the model's drive delay [samples].
    cutoff : float
        Zero-phase low-pass cut-off, a fraction of Nyquist in (0, 1)
        (:func:`~.friction.estimate_cutoff`: below half the lowest mode).
    mass_over_kf, damping_over_kf : float
        The nominal model's m/Kf [A s^2/m] and d/Kf [A s/m].
    smoothing_velocity : float
        v_s of the friction term [m/s] (the friction estimate's, or a default).
    lost_at : sequence of int
        Lost readings, bridged (:func:`~.friction.force_balance_signals`).

    Returns
    -------
    SlopeEstimate or None
        None when the trial is too short or has no command.

    """
    check_cutoff(cutoff)
    u = np.asarray(u_applied, dtype=float)
    peak = float(np.max(np.abs(u))) if u.size else 0.0
    if u.size < 4 * _EDGE or int(delay_samples) >= u.size or not peak > 0.0:
        return None
    current, lowpassed, v, acc = force_balance_signals(y, u, sample_time, delay_samples,
                                                       cutoff, lost_at)
    w = current / peak
    x = np.column_stack([lowpassed(current), lowpassed(current * w ** 2),
                         lowpassed(current * w ** 4), -np.tanh(v / smoothing_velocity),
                         -np.ones_like(v)])
    lhs = mass_over_kf * acc + damping_over_kf * v
    use = slice(_EDGE, u.size - _EDGE)
    coef = np.linalg.lstsq(x[use], lhs[use], rcond=None)[0]
    if not (np.all(np.isfinite(coef)) and coef[0] > 0.0):
        return None
    return SlopeEstimate(tuple(float(c) for c in coef[:3]), peak, u.size - 2 * _EDGE)
