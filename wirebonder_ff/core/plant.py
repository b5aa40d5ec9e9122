"""
Hammerstein plant: current saturation followed by rigid-body dynamics.

The simulated machine (paper Fig. 1, eq. 13): the commanded current ``u`` [A]
passes the static magnetic-saturation nonlinearity
``x = g(u) = i_max * tanh(u / i_max)`` and drives the linear dynamics
``P(s) = Kf / (m s^2 + d s)``, optionally in series with one flexible mode
``wn^2 / (s^2 + 2 zeta wn s + wn^2)`` between the moving mass and the encoder.
The input is held over each sample interval (zero-order hold, ZOH) and the
encoder output is disturbed by white noise and quantised.
"""

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from scipy.signal import cont2discrete

__all__ = [
    'PlantParameters', 'saturation', 'inverse_saturation', 'continuous_model',
    'discrete_model', 'HammersteinPlant',
]


@dataclass(frozen=True)
class PlantParameters:
    """
    Physical parameters of one axis.

    Attributes
    ----------
    mass : float
        Moving mass m [kg].
    motor_constant : float
        Motor constant Kf [N/A].
    damping : float
        Viscous damping d [N s/m].
    i_max : float
        Current saturation parameter [A]; ``math.inf`` makes the plant linear.
    servo_rate_hz : float
        Sample rate [Hz]; ``Ts = 1 / servo_rate_hz``.
    noise_std : float
        Standard deviation of the white output noise v [m].
    encoder_resolution : float
        Encoder quantisation step [m]; 0 disables quantisation.
    flex_frequency_hz : float
        Natural frequency of the optional flexible mode [Hz]; 0 disables it.
    flex_damping : float
        Relative damping zeta of the flexible mode [-].
    seed : int
        Seed of the noise generator.
    brake_damping : float
        Extra viscous damping [N s/m] while the amplifier is disabled (no command
        for too long): its dynamic brake, the motor phases shorted, about Kf^2 / R.

    """

    mass: float = 0.9
    motor_constant: float = 15.0
    damping: float = 3.0
    i_max: float = 10.0
    servo_rate_hz: float = 2000.0
    noise_std: float = 20e-9
    encoder_resolution: float = 5e-9
    flex_frequency_hz: float = 0.0
    flex_damping: float = 0.05
    seed: int = 1
    brake_damping: float = 150.0

    def __post_init__(self):
        """Validate the parameters; raise ``ValueError`` naming the bad one."""
        positive = {'mass': self.mass, 'motor_constant': self.motor_constant,
                    'i_max': self.i_max, 'servo_rate_hz': self.servo_rate_hz}
        for name, value in positive.items():
            if not (value > 0.0) or math.isnan(value):
                raise ValueError(f'{name} = {value!r} must be > 0')
        nonneg = {'damping': self.damping, 'noise_std': self.noise_std,
                  'encoder_resolution': self.encoder_resolution,
                  'flex_frequency_hz': self.flex_frequency_hz,
                  'flex_damping': self.flex_damping, 'brake_damping': self.brake_damping}
        for name, value in nonneg.items():
            if not (value >= 0.0) or not math.isfinite(value):
                raise ValueError(f'{name} = {value!r} must be finite and >= 0')
        if not math.isfinite(self.mass * self.motor_constant * self.servo_rate_hz):
            raise ValueError('mass, motor_constant and servo_rate_hz must be finite')
        if self.flex_frequency_hz >= 0.5 * self.servo_rate_hz:
            raise ValueError(
                f'flex_frequency_hz = {self.flex_frequency_hz} must be below the '
                f'Nyquist frequency {0.5 * self.servo_rate_hz} Hz')

    @property
    def sample_time(self):
        """Sample time Ts [s]."""
        return 1.0 / self.servo_rate_hz


def saturation(u, i_max):
    """
    Magnetic current saturation ``g(u) = i_max * tanh(u / i_max)`` (paper eq. 13).

    Parameters
    ----------
    u : float or numpy.ndarray
        Commanded current [A].
    i_max : float
        Saturation parameter [A]; ``inf`` gives the identity.

    Returns
    -------
    float or numpy.ndarray
        Force-producing current x [A].

    """
    if math.isinf(i_max):
        return u
    return i_max * np.tanh(np.divide(u, i_max))


def inverse_saturation(x, i_max):
    """
    Inverse ``g^-1(x) = i_max * atanh(x / i_max)`` for ``|x| < i_max``.

    Parameters
    ----------
    x : float or numpy.ndarray
        Force-producing current [A], ``|x| < i_max``.
    i_max : float
        Saturation parameter [A].

    Returns
    -------
    float or numpy.ndarray
        Current command u [A]; NaN outside the domain (no guard here, see
        :func:`wirebonder_ff.core.wiener.wiener_nonlinearity` for the guarded one).

    """
    if math.isinf(i_max):
        return x
    return i_max * np.arctanh(np.divide(x, i_max))


def continuous_model(params):
    """
    Continuous-time state-space model of the linear part P.

    Parameters
    ----------
    params : PlantParameters
        Plant parameters.

    Returns
    -------
    tuple of numpy.ndarray
        ``(A, B, C, D)``; states ``[position, velocity]`` [m, m/s], followed by
        ``[encoder position, its rate]`` when the flexible mode is on; input x [A];
        output the encoder position [m].

    """
    m, kf, d = params.mass, params.motor_constant, params.damping
    if params.flex_frequency_hz <= 0.0:
        a = np.array([[0.0, 1.0], [0.0, -d / m]])
        b = np.array([[0.0], [kf / m]])
        c = np.array([[1.0, 0.0]])
    else:
        wn = 2.0 * math.pi * params.flex_frequency_hz
        z = params.flex_damping
        a = np.array([[0.0, 1.0, 0.0, 0.0],
                      [0.0, -d / m, 0.0, 0.0],
                      [0.0, 0.0, 0.0, 1.0],
                      [wn ** 2, 0.0, -wn ** 2, -2.0 * z * wn]])
        b = np.array([[0.0], [kf / m], [0.0], [0.0]])
        c = np.array([[0.0, 0.0, 1.0, 0.0]])
    return a, b, c, np.zeros((1, 1))


def discrete_model(params):
    """
    ZOH discretisation of P at the servo rate.

    Parameters
    ----------
    params : PlantParameters
        Plant parameters.

    Returns
    -------
    tuple of numpy.ndarray
        ``(Ad, Bd, Cd, Dd)`` with ``x[k+1] = Ad x[k] + Bd u[k]``, ``y[k] = Cd x[k]``.

    """
    ad, bd, cd, dd, _ = cont2discrete(continuous_model(params), params.sample_time,
                                      method='zoh')
    return ad, bd, cd, dd


class HammersteinPlant:
    """
    Sample-by-sample simulation of the Hammerstein plant with a noisy encoder.

    The same object serves the offline core and the ``plant_simulator`` node, so
    both draw the same noise for the same seed. ``measurement`` is the encoder
    reading ``y_k`` of the current sample; :meth:`advance` applies the current
    ``u_k`` over one sample interval (ZOH) and takes the reading of ``k + 1``.
    Per sample nothing is allocated: the state is kept in Python floats and the
    noise is drawn in blocks into a preallocated buffer.

    Parameters
    ----------
    params : PlantParameters
        Plant parameters (validated on construction).
    noise_block : int
        Number of noise samples drawn at once.

    """

    def __init__(self, params, noise_block=4096):
        self.params = params
        ad, bd, cd, _ = discrete_model(params)
        self._ad = tuple(tuple(float(v) for v in row) for row in ad)
        self._bd = tuple(float(v) for v in bd[:, 0])
        braked = dataclasses.replace(params, damping=params.damping + params.brake_damping)
        self._ad_braked = tuple(tuple(float(v) for v in row) for row in discrete_model(braked)[0])
        self._cd = tuple(float(v) for v in cd[0, :])
        self._n = len(self._bd)
        self._i_max = float(params.i_max)
        self._q = float(params.encoder_resolution)
        self._noise_std = float(params.noise_std)
        self._rng = np.random.default_rng(params.seed)
        self._noise = np.empty(int(noise_block))
        self._noise_index = len(self._noise)
        self.state = [0.0] * self._n
        self.sample = 0
        self.nonfinite_commands = 0
        self.measurement = self._measure()

    def _next_noise(self):
        if self._noise_index == len(self._noise):
            self._rng.standard_normal(out=self._noise)
            self._noise_index = 0
        v = self._noise[self._noise_index]
        self._noise_index += 1
        return float(v)

    def _measure(self):
        y = 0.0
        for ci, xi in zip(self._cd, self.state):
            y += ci * xi
        if self._noise_std > 0.0:
            y += self._noise_std * self._next_noise()
        if self._q > 0.0:
            y = self._q * math.floor(y / self._q + 0.5)
        return y

    @property
    def position(self):
        """Noise-free encoder-side position of the current sample [m]."""
        return sum(ci * xi for ci, xi in zip(self._cd, self.state))

    @property
    def time(self):
        """Time of the current sample t_k [s]."""
        return self.sample * self.params.sample_time

    def force_current(self, u):
        """Force-producing current x = g(u) [A] for a command u [A]."""
        if math.isinf(self._i_max):
            return u
        return self._i_max * math.tanh(u / self._i_max)

    def advance(self, u, braked=False):
        """
        Apply the command u_k over one sample and read the encoder at k + 1.

        Parameters
        ----------
        u : float
            Commanded current [A]. A non-finite command is treated as zero and
            counted in ``nonfinite_commands``.
        braked : bool
            The amplifier is disabled: no current, and the dynamic brake adds
            ``brake_damping`` (``u`` is ignored).

        Returns
        -------
        float
            The new measurement y_{k+1} [m].

        """
        u = float(u)
        if not math.isfinite(u):
            self.nonfinite_commands += 1
            u = 0.0
        w = 0.0 if braked else self.force_current(u)
        x = self.state
        self.state = [sum(a * xj for a, xj in zip(row, x)) + b * w
                      for row, b in zip(self._ad_braked if braked else self._ad, self._bd)]
        self.sample += 1
        self.measurement = self._measure()
        return self.measurement
