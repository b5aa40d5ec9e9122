"""
The learner's nominal linear model: current loop, rigid body, flexible-mode factors.

``P(s) = wc / (s + wc) * Kf / (m s^2 + d s) * prod_i wn_i^2 / (s^2 + 2 zeta_i wn_i s +
wn_i^2)`` from the force-producing current command [A] to the encoder position
[m]: the form of :func:`wirebonder_ff.core.plant.continuous_model` (a first-order
current loop of bandwidth ``wc = 2 pi current_loop_hz``, the encoder = motor
position through the mode), with any number of modes in series. With no modes
and no current loop it is the rigid-body model of
:class:`~wirebonder_ff.core.plant_parameters.PlantParameters`; with one mode and
the plant's current loop it equals the plant's linear model exactly.
ZOH-discretised at the servo rate like the plant.
"""

from dataclasses import dataclass
import math

import numpy as np
from scipy.signal import cont2discrete

__all__ = ['NominalModel', 'discrete_frequency_response']


@dataclass(frozen=True)
class NominalModel:
    """
    Nominal linear model with flexible modes.

    Attributes
    ----------
    mass : float
        Moving mass m [kg], > 0.
    motor_constant : float
        Motor constant Kf [N/A], > 0.
    damping : float
        Viscous damping d [N s/m], >= 0.
    flex_frequency_hz : tuple of float
        Natural frequencies of the flexible modes [Hz], each in (0, Nyquist).
    flex_damping : tuple of float
        Their relative damping zeta [-], each > 0, same length.
    servo_rate_hz : float
        Sample rate [Hz].
    delay_samples : int
        Input (transport) delay [samples], >= 0: ``z^-delay`` in front of the
        ZOH model.
    current_loop_hz : float
        -3 dB bandwidth of a first-order current loop ``wc / (s + wc)`` in
        front of the rigid body [Hz], >= 0; 0: an ideal current loop.

    """

    mass: float
    motor_constant: float
    damping: float
    flex_frequency_hz: tuple = ()
    flex_damping: tuple = ()
    servo_rate_hz: float = 2000.0
    delay_samples: int = 0
    current_loop_hz: float = 0.0

    def __post_init__(self):
        """Validate; raise ``ValueError`` naming the bad field."""
        for name in ('mass', 'motor_constant', 'servo_rate_hz'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f'{name} = {value!r} must be finite and > 0')
        if not (math.isfinite(self.damping) and self.damping >= 0.0):
            raise ValueError(f'damping = {self.damping!r} must be finite and >= 0')
        freqs = tuple(float(v) for v in np.atleast_1d(self.flex_frequency_hz))
        zetas = tuple(float(v) for v in np.atleast_1d(self.flex_damping))
        if len(freqs) != len(zetas):
            raise ValueError(f'flex_frequency_hz ({len(freqs)}) and flex_damping '
                             f'({len(zetas)}) must have the same length')
        nyquist = 0.5 * self.servo_rate_hz
        for f in freqs:
            if not (math.isfinite(f) and 0.0 < f < nyquist):
                raise ValueError(f'flex_frequency_hz = {f!r} must be in (0, {nyquist}) Hz')
        for z in zetas:
            if not (math.isfinite(z) and z > 0.0):
                raise ValueError(f'flex_damping = {z!r} must be finite and > 0')
        if not (math.isfinite(self.current_loop_hz) and self.current_loop_hz >= 0.0):
            raise ValueError(f'current_loop_hz = {self.current_loop_hz!r} must be finite and '
                             '>= 0 (0: ideal)')
        object.__setattr__(self, 'current_loop_hz', float(self.current_loop_hz))
        if int(self.delay_samples) != self.delay_samples or not 0 <= self.delay_samples <= 100:
            raise ValueError(f'delay_samples = {self.delay_samples!r} must be an integer in '
                             '[0, 100]')
        object.__setattr__(self, 'delay_samples', int(self.delay_samples))
        object.__setattr__(self, 'flex_frequency_hz', freqs)
        object.__setattr__(self, 'flex_damping', zetas)

    @classmethod
    def from_plant_parameters(cls, params):
        """
        Take the linear part of :class:`~wirebonder_ff.core.plant_parameters.PlantParameters`.

        Parameters
        ----------
        params : wirebonder_ff.core.plant_parameters.PlantParameters
            Its flexible mode (if ``flex_frequency_hz > 0``) becomes the only mode,
            its ``current_loop_bandwidth_hz`` the current loop.

        Returns
        -------
        NominalModel
            The same linear model.

        """
        modes = params.flex_frequency_hz > 0.0
        return cls(mass=params.mass, motor_constant=params.motor_constant,
                   damping=params.damping,
                   flex_frequency_hz=(params.flex_frequency_hz,) if modes else (),
                   flex_damping=(params.flex_damping,) if modes else (),
                   servo_rate_hz=params.servo_rate_hz,
                   current_loop_hz=params.current_loop_bandwidth_hz)

    @property
    def sample_time(self):
        """Sample time Ts [s]."""
        return 1.0 / self.servo_rate_hz

    @property
    def mass_over_kf(self):
        """``m / Kf`` [A s^2/m], the identifiable mass parameter."""
        return self.mass / self.motor_constant

    @property
    def damping_over_kf(self):
        """``d / Kf`` [A s/m]."""
        return self.damping / self.motor_constant

    @property
    def modes(self):
        """Return ``[(frequency_hz, zeta), ...]``."""
        return list(zip(self.flex_frequency_hz, self.flex_damping))

    def continuous(self):
        """
        Continuous-time state-space model.

        Returns
        -------
        tuple of numpy.ndarray
            ``(A, B, C, D)``; states ``[position, velocity]`` then, per mode,
            ``[its output, its rate]`` (mode i is driven by the output of mode
            i - 1, the first by the motor position), then the applied current
            [A] when ``current_loop_hz > 0``; output the last position.

        """
        return _continuous(self.mass_over_kf, self.damping_over_kf,
                           [2.0 * math.pi * f for f in self.flex_frequency_hz],
                           self.flex_damping, 2.0 * math.pi * self.current_loop_hz)

    def discrete(self):
        """ZOH model ``(Ad, Bd, Cd, Dd)`` at the servo rate, the delay as shift states last."""
        ad, bd, cd, dd, _ = cont2discrete(self.continuous(), self.sample_time, method='zoh')
        nd = self.delay_samples
        if nd == 0:
            return ad, bd, cd, dd
        n = ad.shape[0]
        a = np.zeros((n + nd, n + nd))
        a[:n, :n] = ad
        a[:n, n + nd - 1:] = bd          # the oldest shift state drives the plant
        for i in range(nd - 1):
            a[n + i + 1, n + i] = 1.0    # shift: s_(i+1) <- s_i
        b = np.zeros((n + nd, 1))
        b[n, 0] = 1.0                    # the newest command enters s_0
        c = np.hstack([cd, np.zeros((1, nd))])
        return a, b, c, dd

    def frequency_response(self, frequencies_hz):
        """
        Frequency response of the ZOH-discretised model.

        Parameters
        ----------
        frequencies_hz : numpy.ndarray
            Frequencies [Hz], below Nyquist.

        Returns
        -------
        numpy.ndarray
            Complex ``P(e^{j w Ts})`` [m/A].

        """
        return discrete_frequency_response(self.discrete(), frequencies_hz, self.sample_time)


def _continuous(a2, a1, wns, zetas, wc=0.0):
    """
    State space of ``wc / (s + wc) / (a2 s^2 + a1 s) * prod wn^2 / (s^2 + 2 z wn s + wn^2)``.

    ``wc`` [rad/s] = 0 leaves the current-loop factor out (an ideal loop).
    """
    n = 2 + 2 * len(wns)
    a = np.zeros((n, n))
    a[0, 1] = 1.0
    a[1, 1] = -a1 / a2
    b = np.zeros((n, 1))
    b[1, 0] = 1.0 / a2
    for i, (wn, z) in enumerate(zip(wns, zetas)):
        k = 2 + 2 * i
        a[k, k + 1] = 1.0
        a[k + 1, k - 2] = wn ** 2
        a[k + 1, k] = -wn ** 2
        a[k + 1, k + 1] = -2.0 * z * wn
    c = np.zeros((1, n))
    c[0, n - 2] = 1.0
    if wc > 0.0:  # the applied current i' = wc (x - i) drives the rigid body
        a = np.block([[a, b], [np.zeros((1, n)), np.array([[-wc]])]])
        b = np.vstack([np.zeros((n, 1)), [[wc]]])
        c = np.hstack([c, [[0.0]]])
    return a, b, c, np.zeros((1, 1))


def discrete_frequency_response(ss, frequencies_hz, sample_time):
    """
    ``C (z I - A)^-1 B + D`` at ``z = exp(j 2 pi f Ts)`` for a discrete SISO model.

    Parameters
    ----------
    ss : tuple of numpy.ndarray
        ``(A, B, C, D)``.
    frequencies_hz : numpy.ndarray
        Frequencies [Hz].
    sample_time : float
        Ts [s].

    Returns
    -------
    numpy.ndarray
        Complex response, shape of ``frequencies_hz``.

    """
    a, b, c, d = (np.atleast_2d(np.asarray(m, dtype=float)) for m in ss)
    f = np.asarray(frequencies_hz, dtype=float)
    z = np.exp(2j * np.pi * f.ravel() * sample_time)
    n = a.shape[0]
    lhs = z[:, None, None] * np.eye(n)[None] - a[None]
    x = np.linalg.solve(lhs, np.broadcast_to(b, (z.size, n, 1)).astype(complex))
    h = (c @ x)[:, 0, 0] + d[0, 0]
    return h.reshape(f.shape)
