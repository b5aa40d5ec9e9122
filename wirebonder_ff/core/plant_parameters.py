"""
The physical parameters of the simulated plant and its integration step.

:class:`PlantParameters` holds the mass, damping, motor constant, saturation,
flexible mode, encoder and the physics outside the learner's model class
(transport delay, current loop, force ripple, Coulomb friction; all off by
default), validated on construction. Its ``substeps`` is the number of
sub-steps per sample of the nonlinear integration of
:class:`~wirebonder_ff.core.plant.HammersteinPlant`, bounded by
:data:`MAX_SUBSTEPS` and chosen by the ``SUBSTEP_*`` rules below.
"""

from dataclasses import dataclass
import math

import numpy as np

from .saturation import check_table, Saturation, SATURATION_SHAPES

__all__ = ['PlantParameters', 'MAX_SUBSTEPS']


#: Upper bound of the sub-steps per sample of the nonlinear integration; a
#: friction smoothing velocity that would need more is refused.
MAX_SUBSTEPS = 200


#: Sub-steps are chosen so that h * max|d(force / m)/dv| <= SUBSTEP_STIFFNESS (the
#: friction's stiffness) and, with force ripple and a current loop, h * w_c <=
#: SUBSTEP_BANDWIDTH (the current's transient inside the ripple force), and never
#: fewer than MIN_SUBSTEPS. Measured against solve_ivp (test_core_plant_physics):
#: a closed-loop trial agrees within 0.5 nm, a tenth of the 5 nm encoder step.
SUBSTEP_STIFFNESS = 0.125


SUBSTEP_BANDWIDTH = 0.6


#: ... and h <= v_s / SUBSTEP_ACCELERATION [m/s^2]: a velocity reversal at that
#: acceleration crosses the smoothing band in one sub-step.
SUBSTEP_ACCELERATION = 40.0


MIN_SUBSTEPS = 8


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
    saturation_shape : str
        ``tanh`` (paper eq. 13), ``algebraic`` or ``table``
        (:mod:`wirebonder_ff.core.saturation`).
    table_current, table_force : tuple of float
        The measured curve of ``saturation_shape = 'table'``: commanded current [A]
        and equivalent linear current [A], strictly increasing.
    friction_coulomb : float
        Coulomb friction force F_c [N]; 0 disables it.
    friction_smoothing_velocity : float
        Velocity v_s [m/s] over which the sign of the friction is smoothed,
        ``F_c tanh(v / v_s)``.
    ripple_amplitude : float
        Relative force ripple a [-], ``Kf(p) = Kf (1 + a sin(2 pi p / P_r + phase))``,
        ``< 1``; 0 disables it.
    ripple_period : float
        Its spatial period P_r [m].
    ripple_phase : float
        Its phase at the encoder's zero [rad].
    current_loop_bandwidth_hz : float
        Bandwidth of the first-order current loop [Hz]; 0 = ideal (no lag).
    delay_samples : int
        Transport delay of the command inside the drive [samples], >= 0.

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
    saturation_shape: str = 'tanh'
    table_current: tuple = ()
    table_force: tuple = ()
    friction_coulomb: float = 0.0
    friction_smoothing_velocity: float = 1e-3
    ripple_amplitude: float = 0.0
    ripple_period: float = 0.03
    ripple_phase: float = 0.0
    current_loop_bandwidth_hz: float = 0.0
    delay_samples: int = 0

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
        self._check_physics()

    def _check_physics(self):
        """Validate the parameters of the physics outside the model class."""
        if self.saturation_shape not in SATURATION_SHAPES:
            raise ValueError(f'saturation_shape = {self.saturation_shape!r}: allowed values '
                             f'are {", ".join(SATURATION_SHAPES)}')
        if self.saturation_shape == 'table':
            check_table(self.table_current, self.table_force)
        nonneg = {'friction_coulomb': self.friction_coulomb,
                  'current_loop_bandwidth_hz': self.current_loop_bandwidth_hz,
                  'ripple_amplitude': self.ripple_amplitude}
        for name, value in nonneg.items():
            if isinstance(value, bool) or not (value >= 0.0) or not math.isfinite(value):
                raise ValueError(f'{name} = {value!r} must be finite and >= 0')
        positive = {'friction_smoothing_velocity': self.friction_smoothing_velocity,
                    'ripple_period': self.ripple_period}
        for name, value in positive.items():
            if isinstance(value, bool) or not (value > 0.0) or not math.isfinite(value):
                raise ValueError(f'{name} = {value!r} must be finite and > 0')
        if isinstance(self.ripple_phase, bool) or not math.isfinite(self.ripple_phase):
            raise ValueError(f'ripple_phase = {self.ripple_phase!r} must be finite')
        if self.ripple_amplitude >= 1.0:
            raise ValueError(f'ripple_amplitude = {self.ripple_amplitude!r} must be < 1 '
                             '(the force constant Kf (1 + a sin) must not change sign)')
        d = self.delay_samples
        if isinstance(d, bool) or not isinstance(d, (int, np.integer)) or not 0 <= d <= 1000:
            raise ValueError(f'delay_samples = {d!r} must be an integer in [0, 1000]')
        if self.substeps > MAX_SUBSTEPS:
            raise ValueError(
                f'friction_smoothing_velocity = {self.friction_smoothing_velocity!r} m/s is too '
                f'small for friction_coulomb = {self.friction_coulomb!r} N at '
                f'{self.servo_rate_hz!r} Hz: it needs {self.substeps} integration sub-steps '
                f'per sample (at most {MAX_SUBSTEPS})')

    @property
    def nonlinear_dynamics(self):
        """Whether friction or force ripple make the dynamics state-dependent."""
        return self.friction_coulomb > 0.0 or self.ripple_amplitude > 0.0

    @property
    def substeps(self):
        """
        Sub-steps M per sample of the nonlinear integration (1 when it is not needed).

        ``M >= MIN_SUBSTEPS``, ``(Ts / M) F_c / (m v_s) <= SUBSTEP_STIFFNESS`` (the
        friction's largest slope, as a rate, resolved by the explicit stages),
        ``(Ts / M) SUBSTEP_ACCELERATION <= v_s`` with friction and, with ripple,
        ``(Ts / M) w_c <= SUBSTEP_BANDWIDTH``.
        """
        if not self.nonlinear_dynamics:
            return 1
        stiffness = self.friction_coulomb / (self.mass * self.friction_smoothing_velocity)
        m = max(MIN_SUBSTEPS, math.ceil(stiffness * self.sample_time / SUBSTEP_STIFFNESS - 1e-9))
        if self.friction_coulomb > 0.0:
            m = max(m, math.ceil(self.sample_time * SUBSTEP_ACCELERATION
                                 / self.friction_smoothing_velocity - 1e-9))
        if self.ripple_amplitude > 0.0:
            wc = 2.0 * math.pi * self.current_loop_bandwidth_hz
            m = max(m, math.ceil(wc * self.sample_time / SUBSTEP_BANDWIDTH - 1e-9))
        return m

    @property
    def saturation(self):
        """Return the :class:`~wirebonder_ff.core.saturation.Saturation` of the plant."""
        return Saturation(self.saturation_shape, self.i_max, self.table_current,
                          self.table_force)

    @property
    def sample_time(self):
        """Sample time Ts [s]."""
        return 1.0 / self.servo_rate_hz
