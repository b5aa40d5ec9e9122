"""
The training trial's closed loop as the learner models it: the output-error cost.

The control-relevant cost of the paper, ``||SP_hat (f_NOILC - f)||^2``, is the
tracking error a feedforward f would leave, predicted through the nominal LTI
model SP_hat. On a stage with Coulomb friction that prediction fails exactly
where it matters: within the sample of a move start the friction is a damping
``F_c / v_s`` far stiffer than the stage, and input sequences that the stage
ignores there (the zero at -1 of the ZOH double integrator, excited at the
move start) SP_hat takes for errors of several times the noise floor. Fitted
through SP_hat, the simulated-inverse model
(:mod:`wirebonder_ff.core.simulated_inverse`) copies those components of
f_NOILC and misses m/Kf by 7e-5 and phi by 0.17 % on a 5 % friction stage,
3.7-4 x the noise floor on new tasks (5-8 x on the fastest).

:class:`ClosedLoopModel` instead simulates the trial itself through the model:
the Hammerstein plant of the learner's model class (``phi tanh(u / phi)``, or
the algebraic sigmoid, then the rigid body with Coulomb friction
``theta_c tanh(v / v_s)``, with jerk / snap gains a current-loop lag or a
flexible mode, the drive's delay) in the loop with the controller's
own PID (the same discrete filter, the loop delay), driven by the reference and
f_NOILC. If the model is right, it tracks r under f_NOILC as the stage did:
the misfit ``e_model - e_measured`` (the measured error of the trial of f_NOILC,
corrected for late commands; zero when unknown) is the cost, output error in
closed loop (:meth:`ClosedLoopModel.misfit`). The plant is
:class:`~wirebonder_ff.core.plant.HammersteinPlant` with the model's
parameters (noise and quantisation off): the learner's model class, not the
simulated machine's truth, which never enters.

Arrays: signals are 1-D over the trial's samples.
"""

from dataclasses import dataclass
import math

import numpy as np

from .bases import RIPPLE_PERIOD
from .feedback import DiscreteFeedback, PidGains
from .plant import HammersteinPlant
from .plant_parameters import PlantParameters
from .simulated_inverse import check_inverse_bases, output_dynamics
from .trials import CommandDelay

__all__ = ['ClosedLoopModel', 'split_dynamics']

#: Saturation shapes of the model plant, by the output nonlinearity that inverts them.
_SHAPES = {'atanh': 'tanh', 'algebraic': 'algebraic', 'identity': 'tanh'}


def split_dynamics(c1, c2, lag):
    """
    Split output dynamics ``1 + c1 s + c2 s^2`` into a lag and a mode.

    ``(1 + tau s)(1 + a s + b s^2) = 1 + (tau + a) s + (b + tau a) s^2 + tau b s^3``:
    to second order ``a = c1 - tau``, ``b = c2 - tau a``.

    Parameters
    ----------
    c1 : float
        First-order coefficient [s].
    c2 : float
        Second-order coefficient [s^2].
    lag : float
        tau [s], > 0.

    Returns
    -------
    w : float
        The mode's angular frequency ``1 / sqrt(b)`` [rad/s].
    zeta : float
        Its relative damping ``a w / 2`` [-].

    Raises
    ------
    ValueError
        Unless ``0 < tau <= c1`` and ``b > 0``.

    """
    a = c1 - lag
    b = c2 - lag * a
    if not (lag > 0.0 and a >= 0.0 and b > 0.0 and math.isfinite(b)):
        raise ValueError(f'a lag of {lag!r} s does not split the output dynamics c1 = {c1!r} s, '
                         f'c2 = {c2!r} s^2 into a lag and a mode')
    w = 1.0 / math.sqrt(b)
    return w, 0.5 * a * w


@dataclass(frozen=True)
class ClosedLoopModel:
    """
    The closed loop of the training trials, for the output-error cost.

    Attributes
    ----------
    reference : numpy.ndarray
        The task's reference r [m] as the controller tracks it (not previewed),
        shape ``(N,)``.
    sample_time : float
        Ts [s].
    gains : wirebonder_ff.core.feedback.PidGains
        The feedback gains of the trials.
    loop_delay : int
        ``servo.delay_samples`` [samples].
    drive_delay : int
        The drive's own input delay (``model.delay_samples``) [samples].
    motor_constant : float
        Kf of the model [N/A]; only the ratios theta are identifiable, Kf
        scales the model's mass and forces together.
    u_max : float
        The controller's current limit [A] (``inf``: none).
    measured : numpy.ndarray or None
        The error the trial of f_NOILC had [m], shape ``(N,)``; None: zero (a
        converged NOILC's error is the noise).

    """

    reference: np.ndarray
    sample_time: float
    gains: PidGains
    loop_delay: int = 0
    drive_delay: int = 0
    motor_constant: float = 1.0
    u_max: float = math.inf
    measured: object = None

    def __post_init__(self):
        """Validate; raise ``ValueError`` naming the bad field."""
        r = np.asarray(self.reference, dtype=float)
        if r.ndim != 1 or r.size < 2 or not np.all(np.isfinite(r)):
            raise ValueError('the closed-loop model needs a finite 1-D reference of >= 2 '
                             'samples')
        object.__setattr__(self, 'reference', r)
        if not (math.isfinite(self.sample_time) and self.sample_time > 0.0):
            raise ValueError(f'sample_time = {self.sample_time!r} must be finite and > 0')
        for name in ('loop_delay', 'drive_delay'):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < 0:
                raise ValueError(f'{name} = {value!r} must be an integer >= 0')
            object.__setattr__(self, name, int(value))
        if not (math.isfinite(self.motor_constant) and self.motor_constant > 0.0):
            raise ValueError(f'motor_constant = {self.motor_constant!r} must be finite and > 0')
        if not self.u_max > 0.0:
            raise ValueError(f'u_max = {self.u_max!r} must be > 0')
        if self.measured is not None:
            e = np.asarray(self.measured, dtype=float)
            if e.shape != r.shape or not np.all(np.isfinite(e)):
                raise ValueError('the measured error must be finite and as long as the '
                                 'reference')
            object.__setattr__(self, 'measured', e)

    def plant_parameters(self, theta, bases, coulomb_velocity, phi, nonlinearity='atanh',
                         ripple_period=RIPPLE_PERIOD, current_lag=0.0):
        """
        Return the model plant's parameters.

        Parameters
        ----------
        theta : array_like
            One gain per basis (:func:`~wirebonder_ff.core.simulated_inverse.check_inverse_bases`).
        bases : sequence of str
            Subset of velocity, acceleration, coulomb, jerk, snap. With ``snap``
            the encoder follows the mass through a flexible mode of
            ``w = 1 / sqrt(c2)``, ``zeta = c1 w / 2``; with ``jerk`` alone the
            current follows the command through a lag of ``1 / c1``
            (:func:`~wirebonder_ff.core.simulated_inverse.output_dynamics`).
        coulomb_velocity : float
            v_s [m/s].
        phi : float or None
            Saturation current of the model [A] (None or inf: no saturation).
        nonlinearity : str
            The output nonlinearity whose saturation the plant has: ``atanh``
            (tanh), ``algebraic``, ``identity`` (none).
        ripple_period : float
            P [m] of the ripple gains ``c_s``, ``c_c``: the model's force
            constant ``Kf (1 + a sin(2 pi p / P + phase))`` with ``a = hypot(c_s,
            c_c)``, ``phase = atan2(c_c, c_s)`` plus ``2 pi r_0 / P`` (the model
            plant starts at 0, the reference at ``r_0``).
        current_lag : float
            tau [s] of a current-loop lag besides the mode (needs ``snap``; 0:
            none): the output dynamics ``1 + c1 s + c2 s^2`` are then split as
            ``(1 + tau s)(1 + a s + b s^2)`` to second order, ``a = c1 - tau``,
            ``b = c2 - tau a``, the mode ``w = 1 / sqrt(b)``, ``zeta = a w / 2``
            (:func:`split_dynamics`).

        Returns
        -------
        wirebonder_ff.core.plant_parameters.PlantParameters

        Raises
        ------
        ValueError
            For gains no such plant has (e.g. a lag beyond ``c1``).

        """
        theta_v, theta_m, theta_c = check_inverse_bases(bases, theta)
        c1, c2 = output_dynamics(bases, theta)
        dynamics = {}
        if current_lag > 0.0:
            w, zeta = split_dynamics(c1, c2, current_lag)
            dynamics = {'flex_frequency_hz': w / (2.0 * math.pi), 'flex_damping': zeta,
                        'current_loop_bandwidth_hz': 1.0 / (2.0 * math.pi * current_lag)}
        elif c2 > 0.0:
            dynamics = {'flex_frequency_hz': 1.0 / (2.0 * math.pi * math.sqrt(c2)),
                        'flex_damping': c1 / (2.0 * math.sqrt(c2))}
        elif c1 > 0.0:
            dynamics = {'current_loop_bandwidth_hz': 1.0 / (2.0 * math.pi * c1)}
        gains = dict(zip(tuple(bases), np.asarray(theta, dtype=float).tolist()))
        c_s, c_c = gains.get('ripple_sin', 0.0), gains.get('ripple_cos', 0.0)
        if c_s or c_c:
            dynamics.update(
                ripple_amplitude=math.hypot(c_s, c_c), ripple_period=float(ripple_period),
                ripple_phase=math.atan2(c_c, c_s)
                + 2.0 * math.pi * float(self.reference[0]) / ripple_period)
        if nonlinearity not in _SHAPES:
            raise ValueError(f'the closed-loop model has no saturation for {nonlinearity!r}')
        kf = self.motor_constant
        i_max = math.inf if phi is None or nonlinearity == 'identity' else float(phi)
        return PlantParameters(
            mass=theta_m * kf, motor_constant=kf, damping=max(theta_v, 0.0) * kf,
            i_max=i_max,
            servo_rate_hz=1.0 / self.sample_time, noise_std=0.0, encoder_resolution=0.0,
            saturation_shape=_SHAPES[nonlinearity], friction_coulomb=theta_c * kf,
            friction_smoothing_velocity=float(coulomb_velocity),
            delay_samples=self.drive_delay, **dynamics)

    def error(self, feedforward, theta, bases, coulomb_velocity, phi, nonlinearity='atanh',
              ripple_period=RIPPLE_PERIOD, current_lag=0.0):
        """
        Simulate one trial of the model loop; return its tracking error.

        Parameters
        ----------
        feedforward : numpy.ndarray
            f [A], shape ``(N,)`` (f_NOILC).
        theta, bases, coulomb_velocity, phi, nonlinearity, ripple_period, current_lag
            The model, see :meth:`plant_parameters`.

        Returns
        -------
        numpy.ndarray
            ``e_k = r_k - y_k`` [m], shape ``(N,)``, the model starting at rest at
            ``r_0`` with the feedback state zero.

        """
        return self.run(feedforward, theta, bases, coulomb_velocity, phi, nonlinearity,
                        ripple_period, current_lag)[0]

    def run(self, feedforward, theta, bases, coulomb_velocity, phi, nonlinearity='atanh',
            ripple_period=RIPPLE_PERIOD, current_lag=0.0):
        """
        Simulate one trial of the model loop; return its error and applied commands.

        Parameters are those of :meth:`error`.

        Returns
        -------
        e : numpy.ndarray
            ``e_k = r_k - y_k`` [m], shape ``(N,)``.
        u_applied : numpy.ndarray
            The command the plant applied over ``[t_k, t_k+1]`` (the controller's
            of ``loop_delay`` samples before, clipped at ``u_max``) [A], shape ``(N,)``,
            as the trial records' ``u_applied`` row.

        """
        f = np.asarray(feedforward, dtype=float)
        r = self.reference
        if f.shape != r.shape or not np.all(np.isfinite(f)):
            raise ValueError('the feedforward must be finite and as long as the reference')
        plant = HammersteinPlant(self.plant_parameters(theta, bases, coulomb_velocity, phi,
                                                       nonlinearity, ripple_period,
                                                       current_lag))
        feedback = DiscreteFeedback.from_gains(self.gains, self.sample_time)
        delay = CommandDelay(self.loop_delay)
        update, push, advance = feedback.update, delay.push, plant.advance
        u_max = self.u_max
        rel = (r - r[0]).tolist()
        out = np.empty(r.size)
        applied = np.empty(r.size)
        y = plant.measurement
        for k, (r_k, f_k) in enumerate(zip(rel, f.tolist())):
            e = r_k - y
            out[k] = e
            u = update(e) + f_k
            u = u_max if u > u_max else (-u_max if u < -u_max else u)
            applied[k] = a_k = push(u)
            y = advance(a_k)
        return out, applied

    def misfit(self, feedforward, theta, bases, coulomb_velocity, phi, nonlinearity='atanh',
               ripple_period=RIPPLE_PERIOD, current_lag=0.0):
        """
        Return the simulated minus the measured error of the trial [m] (the output error).

        Parameters are those of :meth:`error`; without ``measured`` this is the
        simulated error itself.
        """
        e = self.error(feedforward, theta, bases, coulomb_velocity, phi, nonlinearity,
                       ripple_period, current_lag)
        return e if self.measured is None else e - self.measured
