"""
The table of the node parameters: defaults, units, ranges, validation.

One table, :data:`PARAMETERS`, lists every tunable of every node as a
:class:`ParameterSpec` with its default, unit, description and allowed range.
The nodes declare their ROS parameters from it (descriptors with ranges) and
validate changes with :func:`check_value`; the offline configuration
(:mod:`wirebonder_ff.core.config`) validates a YAML file through the same table,
so a value the nodes refuse is refused offline too. :func:`node_defaults` gives
one node's defaults.
"""

from dataclasses import dataclass
import math

from .bases import BASES, COULOMB_VELOCITY, RIPPLE_PERIOD
from .feedforward import (FEEDFORWARD_INVERSES, FEEDFORWARD_MODES, FEEDFORWARD_NONLINEARITIES,
                          MAX_PREVIEW, MAX_REFINE_ITERATIONS)
from .feedforward_models import (check_ripple_period, DEFAULT_CANDIDATES, LEAST_RIPPLE_PERIOD,
                                 parse_candidate)
from .saturation import SATURATION_SHAPES

__all__ = ['ParameterSpec', 'PARAMETERS', 'check_value', 'node_defaults']


@dataclass(frozen=True)
class ParameterSpec:
    """
    One parameter of one node.

    Attributes
    ----------
    name : str
        Parameter name, e.g. ``task.distances``.
    default : object
        Default value; its type is the parameter's type (float, int, bool, str,
        list of float).
    description : str
        What it is, with its unit.
    low, high : float
        Inclusive range of a number or of every element of a list.
    choices : tuple of str
        Allowed values of a string parameter (of every element of a string list).
    max_length : int
        Maximum length of a list parameter.
    item_check : callable, optional
        ``item_check(element)`` raising ValueError for a bad element of a string list,
        or ``item_check(value)`` for a bad double beyond its range check.

    """

    name: str
    default: object
    description: str
    low: float = -math.inf
    high: float = math.inf
    choices: tuple = ()
    max_length: int = 64
    item_check: object = None


def _p(*args, **kwargs):
    return ParameterSpec(*args, **kwargs)


_MODES = ('lockstep', 'realtime')

#: Most commands sent ahead with a command (``servo.continuation_samples``; the plant
#: keeps this many of every command it receives).
MAX_CONTINUATION = 64


#: Default measured saturation curve of ``saturation.shape: table``: the default
#: tanh (i_max = 10 A) sampled at 0 .. 30 A, odd extension below 0.
_TABLE_CURRENT = (0.0, 2.5, 5.0, 7.5, 10.0, 15.0, 20.0, 30.0)


_TABLE_FORCE = tuple(round(10.0 * math.tanh(c / 10.0), 4) for c in _TABLE_CURRENT)


PARAMETERS = {
    'plant_simulator': (
        _p('mass', 0.9, 'moving mass m [kg]', 1e-3, 1e3),
        _p('motor_constant', 15.0, 'motor constant Kf [N/A]', 1e-3, 1e4),
        _p('damping', 3.0, 'viscous damping d [N s/m]', 0.0, 1e4),
        _p('i_max', 10.0, 'current saturation parameter i_max [A]', 1e-3, 1e6),
        _p('noise_std', 2e-8, 'encoder noise standard deviation [m]', 0.0, 1e-3),
        _p('encoder_resolution', 5e-9, 'encoder quantisation step [m], 0 = off', 0.0, 1e-3),
        _p('flex_frequency_hz', 0.0, 'flexible mode frequency [Hz], 0 = off', 0.0, 1e5),
        _p('flex_damping', 0.05, 'flexible mode relative damping [-]', 0.0, 10.0),
        _p('brake_damping', 150.0, 'dynamic brake of the disabled amplifier (realtime, no '
           'command for command_timeout) [N s/m]', 0.0, 1e6),
        _p('saturation.shape', 'tanh', 'current saturation curve: tanh (i_max tanh(u / '
           'i_max)), algebraic (u / sqrt(1 + (u / i_max)^2)) or table (measured)',
           choices=SATURATION_SHAPES),
        _p('saturation.table_current', list(_TABLE_CURRENT), 'measured saturation curve '
           '(shape table): commanded currents, strictly increasing, starting at 0 (odd '
           'extension) or spanning 0 [A]', -1e6, 1e6, max_length=256),
        _p('saturation.table_force', list(_TABLE_FORCE), 'measured saturation curve '
           '(shape table): the equivalent linear (force-producing) currents, strictly '
           'increasing [A]', -1e6, 1e6, max_length=256),
        _p('friction.coulomb', 0.0, 'Coulomb friction force F_c [N], 0 = off', 0.0, 1e5),
        _p('friction.smoothing_velocity', 1e-3, 'friction sign smoothed as tanh(v / v_s): '
           'v_s [m/s]', 1e-9, 10.0),
        _p('force_ripple.amplitude', 0.0, 'force ripple a [-], Kf(x) = Kf (1 + a sin(2 pi x '
           '/ period)), 0 = off', 0.0, 0.99),
        _p('force_ripple.period', 0.03, 'force ripple spatial period [m]', 1e-6, 10.0),
        _p('force_ripple.phase', 0.0, 'force ripple phase at the encoder zero [rad], '
           'Kf(x) = Kf (1 + a sin(2 pi x / period + phase))', -10.0, 10.0),
        _p('current_loop.bandwidth_hz', 0.0, 'bandwidth of the first-order current loop '
           '[Hz], 0 = ideal', 0.0, 1e6),
        _p('delay_samples', 0, 'transport delay of the command inside the drive [samples]',
           0, 1000),
        _p('servo_rate_hz', 2000.0, 'servo (sample) rate [Hz]', 10.0, 1e5),
        _p('servo.delay_samples', 2, 'loop delay d from y_k to the application of its '
           'command [samples] (equal in plant_simulator and controller; realtime needs >= 1: '
           'the command has d periods to arrive)', 0, 100),
        _p('mode', 'lockstep', 'lockstep (deterministic) or realtime (wall clock)',
           choices=_MODES),
        _p('seed', 1, 'seed of the encoder noise', 0, 2 ** 31 - 1),
        _p('publish_clock', True, 'publish simulated time on /clock (lockstep)'),
        _p('diagnostics_period', 1.0, 'period of diagnostics messages [s]', 0.05, 60.0),
        _p('heartbeat', 0.2, 'lockstep: republish the waiting sample after this long [s]',
           0.01, 60.0),
        _p('command_timeout', 0.01, 'realtime: when the oldest unanswered sample was '
           'published this long ago the amplifier is off (no current, dynamic brake) [s]',
           0.001, 10.0),
        _p('realtime_priority', 50, 'realtime: SCHED_FIFO priority of the process, 0 = the '
           'normal scheduler (falls back to it, with a warning, where refused)', 0, 99),
    ),
    'controller': (
        _p('servo_rate_hz', 2000.0, 'servo rate [Hz], equal to the plant', 10.0, 1e5),
        _p('mode', 'lockstep', 'lockstep or realtime, equal to the plant', choices=_MODES),
        _p('servo.delay_samples', 2, 'loop delay d from y_k to the application of its '
           'command [samples] (equal in plant_simulator and controller; realtime needs >= 1: '
           'the command has d periods to arrive)', 0, 100),
        _p('servo.continuation_samples', 24, 'commands sent ahead with every command, for '
           'the plant to apply while later ones are late (realtime): the feedback term held, '
           'the feedforward followed [samples], 0 = none', 0, MAX_CONTINUATION),
        _p('feedback.kp', 2842.446, 'PID proportional gain [A/m]', 0.0, 1e9),
        _p('feedback.ki', 107157.69, 'PID integral gain [A/(m s)]', 0.0, 1e12),
        _p('feedback.kd', 20.10619, 'PID derivative gain [A s/m]', 0.0, 1e6),
        _p('feedback.tau', 8.841941e-4, 'PID derivative filter time constant [s]', 0.0, 1.0),
        _p('u_max', 12.0, 'actuator limit [A]', 1e-3, 1e4),
        _p('error_limit', 2e-3, 'tracking error that aborts a trial [m]', 1e-9, 1.0),
        _p('task.distances', [0.01] * 5, 'move distances [m], out and back', 1e-6, 1.0),
        _p('task.accelerations', [20.0, 35.0, 50.0, 65.0, 80.0],
           'peak accelerations of the moves [m/s^2]', 1e-3, 1e4),
        _p('task.dwell', 0.02, 'rest after every segment [s]', 0.0, 10.0),
        _p('task.lead', 0.01, 'rest before the first move [s]', 0.0, 10.0),
        _p('task.settle', 0.1, 'rest after the last move [s]; NOILC keeps f at zero here',
           0.0, 10.0),
        _p('task.kind', 'moves', 'moves: the out-and-back moves of task.distances and '
           'task.accelerations; reference: the samples of task.reference (an excitation trial '
           'of identification, meta excitation true)', choices=('moves', 'reference')),
        _p('task.reference', [0.0], 'reference of task.kind reference, one per sample [m] (at '
           'least 2; a start away from the stage is homed to first)', -10.0, 10.0,
           max_length=10_000_000),
        _p('feedforward.mode', 'none', 'none | linear | wiener | ilc',
           choices=FEEDFORWARD_MODES),
        _p('feedforward.theta', [0.0, 0.0],
           'one gain per feedforward.bases entry: [theta1 A s/m, theta2 A s^2/m] for the '
           "paper's [velocity, acceleration]; coulomb [A], jerk [A s^3/m], snap [A s^4/m], "
           'ripple_sin / ripple_cos [A s^2/m]',
           -1e6, 1e6, max_length=len(BASES)),
        _p('feedforward.phi', 10.0, 'saturation parameter phi of the Wiener feedforward [A]',
           1e-6, 1e9),
        _p('feedforward.signal', [0.0], 'learned feedforward for mode ilc [A], one per sample',
           -1e6, 1e6, max_length=10_000_000),
        # Feedforward models (core/feedforward_models.py): basis and nonlinearity.
        _p('feedforward.bases', ['velocity', 'acceleration'], 'basis functions Psi(r) of '
           'the feedforward, one theta each, each name at most once', choices=BASES,
           max_length=len(BASES)),
        _p('feedforward.nonlinearity', 'atanh', 'h of mode wiener: atanh (phi atanh(x / '
           'phi), the paper), algebraic (x / sqrt(1 - (x / phi)^2)) or monotone (learned, '
           'feedforward.knots and feedforward.log_slopes)', choices=FEEDFORWARD_NONLINEARITIES),
        _p('feedforward.knots', [1.0], 'knots of the monotone h, > 0, strictly increasing '
           '[A]', 1e-9, 1e9, max_length=16),
        _p('feedforward.log_slopes', [0.0], 'log-slopes of the monotone h at its knots, one '
           'per knot [-]', -50.0, 50.0, max_length=16),
        _p('feedforward.coulomb_velocity', COULOMB_VELOCITY, 'smoothing velocity of the '
           'coulomb basis tanh(v / v_s): v_s [m/s]', 1e-9, 10.0),
        _p('feedforward.preview_samples', 0, 'preview of modes linear and wiener beyond '
           'servo.delay_samples: the identified drive delay model.delay_samples [samples]', 0,
           MAX_PREVIEW),
        _p('feedforward.ripple_period', RIPPLE_PERIOD, 'period of the ripple_sin / ripple_cos '
           'bases, acceleration x sin / cos(2 pi r / period) [m]', LEAST_RIPPLE_PERIOD, 1e3),
        _p('feedforward.current_lag', 0.0, 'a simulated inverse: current-loop lag of its '
           'model plant besides the mode of its jerk and snap gains [s]; 0 = none', 0.0, 1.0),
        _p('feedforward.refine_iterations', 0, 'a simulated inverse: NOILC iterations on its '
           'model plant in this loop that refine it, computed at start_trial off the servo '
           'thread; 0 = the first-order inverse', 0, MAX_REFINE_ITERATIONS),
        _p('feedforward.inverse', 'bases', 'input x of h: bases (Psi(r) theta) or simulated '
           '(the sample-by-sample inverse of the rigid body with Coulomb friction of the '
           "velocity, acceleration, coulomb gains along r + c1 r' + c2 r'', c1, c2 the "
           'jerk, snap gains over the acceleration gain, divided by 1 + c . w of the ripple '
           'gains, computed at start_trial)',
           choices=FEEDFORWARD_INVERSES),
        _p('monitoring.publish', True, 'publish reference, tracking_error, feedforward'),
        _p('diagnostics_period', 1.0, 'period of diagnostics messages [s]', 0.05, 60.0),
        _p('stall_timeout', 5.0, 'abort a trial when no encoder sample came for this long [s]',
           0.01, 3600.0),
        _p('homing.threshold', 2e-4, 'a trial starting farther than this from the stage '
           '(after an abort) first brings it back, unrecorded [m]', 0.0, 1.0),
        _p('homing.acceleration', 5.0, 'peak acceleration of the homing move [m/s^2]',
           1e-3, 1e4),
        _p('homing.settle', 0.05, 'rest at the start after homing, before the trial [s]',
           0.0, 10.0),
        _p('realtime_priority', 50, 'realtime: SCHED_FIFO priority of the process, 0 = the '
           'normal scheduler (falls back to it, with a warning, where refused)', 0, 99),
    ),
    'ilc_learner': (
        _p('model.mass', 0.93, 'nominal moving mass [kg]', 1e-3, 1e3),
        _p('model.motor_constant', 14.6, 'nominal motor constant [N/A]', 1e-3, 1e4),
        _p('model.damping', 2.5, 'nominal damping [N s/m]', 0.0, 1e4),
        _p('ilc.trials', 10, 'NOILC trials per run_ilc call', 1, 1000),
        _p('ilc.wf_relative', 1e-6, 'robustness weight relative to we max|SP_hat|^2 (SP_hat '
           'without the drive delay model.delay_samples)', 1e-12, 1e6),
        _p('ilc.we', 1.0, 'error weight', 1e-12, 1e12),
        _p('ilc.max_bad_fraction', 0.01, 'trials with more rejected or lost encoder samples '
           'are not learned from (late commands are corrected for) [-]', 0.0, 1.0),
        _p('ilc.divergence_factor', 2.0, 'rms growth over the best trial that triggers a '
           'rollback [-]', 1.0, 1e6),
        # Issue 10: the nominal model's flexible modes, the initial feedforward, the
        # robustness filter and the identification (excitation) of the nominal model.
        _p('model.flex_frequency_hz', [], 'nominal flexible modes: natural frequencies [Hz] '
           '(empty = rigid body; set by identify)', 1e-3, 1e5, max_length=8),
        _p('model.flex_damping', [], 'nominal flexible modes: relative damping [-], one per '
           'frequency', 1e-6, 10.0, max_length=8),
        _p('model.delay_samples', 0, 'nominal input (computational and drive) delay '
           '[samples] (set by identify)', 0, 100),
        _p('model.current_loop_hz', 0.0, 'nominal first-order current-loop bandwidth [Hz] '
           '(0 = ideal current loop; set by identify)', 0.0, 1e6),
        _p('ilc.initial', 'nominal', 'first NOILC trial of a fresh learner: nominal (the '
           "model's rigid-body feedforward (d/Kf) v + (m/Kf) a) or zero (feedback only)",
           choices=('nominal', 'zero')),
        _p('ilc.robust_filter', True, 'with an identified FRF, filter f after every NOILC '
           'update with the robustness filter Q designed from it'),
        _p('ilc.friction_model', True, 'estimate Coulomb friction from the first NOILC trial '
           'and, when significant, learn through the nominal model with the friction '
           'damping along each trial (time-varying)'),
        _p('ilc.noise_gain', True, 'lower the NOILC learning gain to 1 - sigma^2 / ms(e) once '
           'the error stops falling, sigma the trial-to-trial noise SP_hat did not predict '
           '(less noise learned into f)'),
        _p('ilc.saturation_model', True, "fit the saturation's slope to every NOILC trial "
           '(force balance) and, where it departs from 1, learn through the closed loop with '
           'that slope at each sample (time-varying)'),
        _p('ilc.robust_margin', 0.1, 'required robust convergence margin 1 - max(abs(Q) rho_wc) '
           '[-]', 0.01, 0.9),
        _p('ilc.robust_k_std', 3.0, 'width of the FRF uncertainty disk [standard '
           'deviations]', 0.0, 100.0),
        _p('identify.band_hz', [5.0, 950.0], 'lowest and highest excited frequency [Hz]',
           0.1, 1e5, max_length=2),
        _p('identify.period_samples', 1000, 'samples per multisine period (line spacing 1 / '
           '(period Ts))', 64, 1_000_000),
        _p('identify.periods', 3, 'analysed periods per excitation trial (one more runs '
           'first as the transient)', 3, 100),
        _p('identify.peak_fraction', 0.1, 'multisine peak relative to min(identify.i_max, '
           'u_max) [-]', 1e-3, 0.5),
        _p('identify.knee_hz', 400.0, 'line amplitude proportional to frequency below this, '
           'flat above [Hz]; 0 = flat', 0.0, 1e5),
        _p('identify.velocity', 0.015, 'speed of the constant-velocity moves the excitation '
           'rides on (out, then back) [m/s]', 1e-5, 10.0),
        _p('identify.i_max', 10.0, 'rough saturation current the excitation amplitude is '
           'scaled to [A]', 1e-3, 1e6),
        _p('identify.max_modes', 2, 'most flexible modes fitted', 0, 5),
        _p('identify.max_fit_error', 0.1, 'refuse a fit with a larger relative rms misfit '
           '[-]', 1e-4, 10.0),
        _p('ilc_bf.trials', 6, 'ILC-BF trials per run_ilc_bf call', 1, 1000),
        _p('ilc_bf.mode', 'wiener', 'wiener (phi fixed at the fit), linear, or model (a '
           'model of fit.candidates, its nonlinearity fixed: ilc_bf.model)',
           choices=('wiener', 'linear', 'model')),
        _p('ilc_bf.model', '', 'the fitted model that ilc_bf.mode model relearns; empty = '
           'the best model of the last fit'),
        _p('ilc_bf.w_relative', 1e-8, 'ILC-BF robustness weight (relative)', 0.0, 1e6),
        _p('fit.grid_points', 24, 'phi values in the global search of the fit', 2, 1000),
        _p('fit.candidates', [c.name for c in DEFAULT_CANDIDATES], 'feedforward models '
           'fit_wiener fits and chooses from by leave-one-move-out cross-validation: names '
           'of core/feedforward_models.py CANDIDATES or '
           '"[name=]basis+basis:nonlinearity[:simulated]"',
           max_length=32, item_check=parse_candidate),
        _p('fit.ripple_period', 0.0, 'period of the force ripple the ripple models of '
           'fit.candidates use, e.g. the magnet pole pitch from the motor data sheet [m]; '
           '0 = that of a force ripple the identification found, else estimated from the '
           'training trials (one more parameter)', 0.0, 1e3,
           item_check=check_ripple_period),
        _p('trial_timeout', 60.0, 'time allowed for one trial [s]', 0.1, 3600.0),
        _p('state_dir', '', 'directory of the persisted learned state; empty = '
           '~/.ros/wirebonder_ff/<namespace>/<node name>'),
        _p('controller_name', 'controller', 'the controller node, relative to this namespace'),
        _p('recording.directory', '', 'record the trials of every learning call as a new '
           'rosbag2 (MCAP) in this directory; empty = off'),
        _p('recording.servo_streams', False, 'also record the encoder and current_command '
           'streams of the trials (reconstructed from the trial records)'),
    ),
    'reproduce': (
        _p('flexibility.distances',
           [0.004, 0.007, 0.01, 0.014, 0.02, 0.01, 0.01, 0.01, 0.01, 0.01],
           'distances of the single-move references of the flexibility study [m]', 1e-6, 1.0),
        _p('flexibility.accelerations',
           [50.0, 50.0, 50.0, 50.0, 50.0, 20.0, 35.0, 50.0, 65.0, 80.0],
           'their peak accelerations [m/s^2]', 1e-3, 1e4),
        _p('extrapolation.distances', [0.006, 0.012, 0.016, 0.008],
           'distances of the unseen references [m]', 1e-6, 1.0),
        _p('extrapolation.accelerations', [30.0, 45.0, 70.0, 75.0],
           'their peak accelerations [m/s^2]', 1e-3, 1e4),
        _p('landscape.points', 41, 'grid points per axis of the cost landscape', 3, 401),
        _p('models.ilc_bf', 'chosen', 'feedforward models relearned by ILC-BF per flexibility '
           'reference for their mass-parameter spread: chosen (the best, the paper and the '
           'linear model) or all', choices=('chosen', 'all')),
        _p('identify', True, 'identify the nominal model from excitation trials first, then '
           'run the experiment on the identified model'),
    ),
}


def _spec(node, name):
    for spec in PARAMETERS[node]:
        if spec.name == name:
            return spec
    raise KeyError(f'{node} has no parameter {name!r}')


def check_value(node, name, value):
    """
    Validate one parameter value.

    Parameters
    ----------
    node : str
        Node name (a key of :data:`PARAMETERS`).
    name : str
        Parameter name.
    value : object
        Proposed value.

    Returns
    -------
    object
        The value converted to the parameter's type.

    Raises
    ------
    ValueError
        With a reason that names the parameter, the value and the allowed range.

    """
    spec = _spec(node, name)
    default = spec.default

    def fail(what):
        shown = value if not isinstance(value, (list, tuple)) or len(value) < 8 else \
            f'[{len(value)} values]'
        raise ValueError(f'{node}.{name} = {shown!r} refused: {what}')

    def number(v, integer=False):
        allowed = int if integer else float
        if isinstance(v, bool) or not isinstance(v, allowed):
            hint = ' (write a double with a decimal point, e.g. 1.0)' \
                if isinstance(v, int) and not isinstance(v, bool) else ''
            fail(f'expected {"an integer" if integer else "a double"} in '
                 f'[{spec.low:g}, {spec.high:g}], got {type(v).__name__}{hint}')
        v = float(v)
        if not math.isfinite(v) or not (spec.low <= v <= spec.high):
            fail(f'allowed range is [{spec.low:g}, {spec.high:g}]')
        return v

    if isinstance(default, bool):
        if not isinstance(value, bool):
            fail('expected true or false')
        return value
    if isinstance(default, int):
        number(value, integer=True)
        return int(value)
    if isinstance(default, float):
        v = number(value)
        if spec.item_check is not None:
            try:
                spec.item_check(v)
            except ValueError as err:
                fail(str(err))
        return v
    if isinstance(default, str):
        if not isinstance(value, str) or (spec.choices and value not in spec.choices):
            fail(f'allowed values are {", ".join(spec.choices)}')
        return value
    if default and isinstance(default[0], str):
        return _check_strings(spec, value, fail)
    if not isinstance(value, (list, tuple)):
        fail(f'expected a list of doubles in [{spec.low:g}, {spec.high:g}]')
    if (len(value) == 0 and default) or len(value) > spec.max_length:
        fail(f'length must be {0 if not default else 1} .. {spec.max_length}')
    return [number(v) for v in value]


def _check_strings(spec, value, fail):
    """Validate a string-list value (elements in ``choices``, ``item_check``)."""
    if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
        fail('expected a list of strings')
    if len(value) == 0 or len(value) > spec.max_length:
        fail(f'length must be 1 .. {spec.max_length}')
    if spec.choices:
        bad = [v for v in value if v not in spec.choices]
        if bad:
            fail(f'{", ".join(bad)} not allowed: each must be one of {", ".join(spec.choices)}')
    if spec.item_check is not None:
        for v in value:
            try:
                spec.item_check(v)
            except ValueError as err:
                fail(str(err))
    return list(value)


def node_defaults(node):
    """Return ``{name: default}`` of one node."""
    return {spec.name: spec.default for spec in PARAMETERS[node]}
