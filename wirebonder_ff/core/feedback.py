"""
Discrete feedback controller C: PID with a filtered derivative, Tustin.

``C(s) = kp + ki / s + kd s / (tau s + 1)`` [A/m], discretised with the bilinear
(Tustin) transform at the servo rate and run sample by sample in direct form II
transposed on Python floats, so one update allocates nothing. The same
coefficients give the controller model used for the sensitivities.
"""

from dataclasses import dataclass
import math

import numpy as np
from scipy.signal import cont2discrete

__all__ = ['PidGains', 'design_pid', 'pid_transfer_function', 'DiscreteFeedback']


@dataclass(frozen=True)
class PidGains:
    """
    PID gains.

    Attributes
    ----------
    kp : float
        Proportional gain [A/m].
    ki : float
        Integral gain [A/(m s)].
    kd : float
        Derivative gain [A s/m].
    tau : float
        Time constant of the derivative filter [s]; > 0 when ``kd > 0``.

    """

    kp: float
    ki: float
    kd: float
    tau: float

    def __post_init__(self):
        """Validate the gains; raise ``ValueError`` naming the bad one."""
        for name in ('kp', 'ki', 'kd', 'tau'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f'{name} = {value!r} must be finite and >= 0')
        if self.kd > 0.0 and self.tau <= 0.0:
            raise ValueError('tau must be > 0 when kd > 0 (a pure derivative is improper)')
        if self.kp == 0.0 and self.ki == 0.0 and self.kd == 0.0:
            raise ValueError('at least one of kp, ki, kd must be > 0')


def design_pid(mass, motor_constant, bandwidth_hz, ratio=3.0, integral_fraction=0.1):
    """
    Loop-shaping PID for a rigid body ``Kf / (m s^2)``.

    A lead filter ``K (1 + s / wz) / (1 + s / wp)`` with ``wz = wc / ratio`` and
    ``wp = wc * ratio`` puts the crossover at ``wc = 2 pi bandwidth_hz``; an
    integrator with corner ``integral_fraction * wc`` is added.

    Parameters
    ----------
    mass : float
        Moving mass [kg].
    motor_constant : float
        Motor constant [N/A].
    bandwidth_hz : float
        Target crossover frequency [Hz].
    ratio : float
        Lead ratio (phase lead ``asin((ratio^2 - 1) / (ratio^2 + 1))``).
    integral_fraction : float
        Integrator corner relative to the crossover.

    Returns
    -------
    PidGains
        Gains in the ``kp + ki / s + kd s / (tau s + 1)`` form.

    """
    wc = 2.0 * math.pi * bandwidth_hz
    wz, wp = wc / ratio, wc * ratio
    k = mass * wc ** 2 / motor_constant / ratio
    kd = k * (1.0 / wz - 1.0 / wp)
    return PidGains(kp=k, ki=k * integral_fraction * wc, kd=kd, tau=1.0 / wp)


def pid_transfer_function(gains, sample_time):
    """
    Tustin discretisation of the PID.

    Parameters
    ----------
    gains : PidGains
        Continuous-time gains.
    sample_time : float
        Ts [s].

    Returns
    -------
    tuple of numpy.ndarray
        ``(b, a)``: numerator and denominator in powers of ``z^-1``, ``a[0] = 1``.

    """
    kp, ki, kd, tau = gains.kp, gains.ki, gains.kd, gains.tau
    if ki > 0.0:
        num = [kp * tau + kd, kp + ki * tau, ki]
        den = [tau, 1.0, 0.0]
        if tau == 0.0:
            num, den = [kp, ki], [1.0, 0.0]
    else:
        num = [kp * tau + kd, kp]
        den = [tau, 1.0]
        if tau == 0.0:
            num, den = [kp], [1.0]
    if len(den) == 1:
        return np.array([float(num[0])]), np.array([1.0])
    b, a, _ = cont2discrete((num, den), sample_time, method='bilinear')
    b = np.atleast_1d(np.squeeze(b)).astype(float)
    a = np.asarray(a, dtype=float)
    return b / a[0], a / a[0]


class DiscreteFeedback:
    """
    A discrete SISO filter ``C(z) = b(z^-1) / a(z^-1)`` run sample by sample.

    Parameters
    ----------
    b, a : array_like
        Numerator and denominator in powers of ``z^-1`` (``a[0] != 0``).

    """

    def __init__(self, b, a):
        b = np.asarray(b, dtype=float)
        a = np.asarray(a, dtype=float)
        if a[0] == 0.0:
            raise ValueError('a[0] must be nonzero')
        n = max(len(a), len(b))
        b = np.concatenate([b, np.zeros(n - len(b))]) / a[0]
        a = np.concatenate([a, np.zeros(n - len(a))]) / a[0]
        self.b = b
        self.a = a
        self._b = tuple(float(v) for v in b)
        self._a = tuple(float(v) for v in a)
        self._z = [0.0] * (n - 1)

    @classmethod
    def from_gains(cls, gains, sample_time):
        """Build the Tustin PID of :func:`pid_transfer_function`."""
        return cls(*pid_transfer_function(gains, sample_time))

    def reset(self):
        """Zero the internal state."""
        self._z = [0.0] * len(self._z)

    @property
    def state(self):
        """Return a copy of the direct-form-II-transposed delays."""
        return list(self._z)

    @state.setter
    def state(self, value):
        value = [float(v) for v in value]
        if len(value) != len(self._z) or not all(math.isfinite(v) for v in value):
            raise ValueError('state must be finite and of the filter order')
        self._z = value

    def update(self, e):
        """
        One sample of the controller.

        Parameters
        ----------
        e : float
            Error sample e_k [m].

        Returns
        -------
        float
            Feedback command u_fb,k [A].

        """
        b, a, z = self._b, self._a, self._z
        y = b[0] * e + (z[0] if z else 0.0)
        n = len(z)
        for i in range(n):
            nxt = z[i + 1] if i + 1 < n else 0.0
            z[i] = b[i + 1] * e - a[i + 1] * y + nxt
        return y
