"""
The YAML configuration of the node set, validated, and the objects built from it.

The offline core loads a ``config/*.yaml`` (the ``node: ros__parameters:``
form) with :func:`load_config` (or a parsed mapping with
:func:`config_from_dict`) through the parameter table
:data:`~wirebonder_ff.core.parameter_table.PARAMETERS` and its
:func:`~wirebonder_ff.core.parameter_table.check_value`, the same the nodes
validate with, so a value the nodes refuse is refused offline too. The
``*_from`` builders (:func:`gains_from`, :func:`servo_from`,
:func:`nominal_model_from`, ...) turn one node's values into the core's objects;
:class:`Config` holds the whole validated configuration.
"""

from dataclasses import dataclass
import math

import yaml

from .bases import RIPPLE_PERIOD
from .feedback import DiscreteFeedback, PidGains
from .feedforward import FeedforwardSpec
from .nominal import NominalModel
from .parameter_table import check_value, node_defaults, PARAMETERS
from .plant_parameters import PlantParameters
from .reference import TaskSpec
from .servo import HomingSpec, ServoController

__all__ = ['Config', 'load_config', 'config_from_dict', 'gains_from', 'homing_from', 'servo_from',
           'nominal_model_from', 'rigid_model_from', 'task_from', 'feedforward_from',
           'check_loop_delay']


@dataclass
class Config:
    """
    The whole configuration, validated.

    Attributes
    ----------
    values : dict
        ``{node: {name: value}}`` for every node of
        :data:`~wirebonder_ff.core.parameter_table.PARAMETERS`.

    """

    values: dict

    def __getitem__(self, node):
        """Return the parameter dict of one node."""
        return self.values[node]

    @property
    def plant(self):
        """Return the simulated truth as PlantParameters."""
        p = self.values['plant_simulator']
        return PlantParameters(
            mass=p['mass'], motor_constant=p['motor_constant'], damping=p['damping'],
            i_max=p['i_max'], servo_rate_hz=p['servo_rate_hz'], noise_std=p['noise_std'],
            encoder_resolution=p['encoder_resolution'],
            flex_frequency_hz=p['flex_frequency_hz'], flex_damping=p['flex_damping'],
            seed=p['seed'], brake_damping=p['brake_damping'],
            saturation_shape=p['saturation.shape'],
            table_current=tuple(p['saturation.table_current']),
            table_force=tuple(p['saturation.table_force']),
            friction_coulomb=p['friction.coulomb'],
            friction_smoothing_velocity=p['friction.smoothing_velocity'],
            ripple_amplitude=p['force_ripple.amplitude'],
            ripple_period=p['force_ripple.period'],
            ripple_phase=p['force_ripple.phase'],
            current_loop_bandwidth_hz=p['current_loop.bandwidth_hz'],
            delay_samples=p['delay_samples'])

    @property
    def nominal_model(self):
        """
        Return the rigid body of the learner's nominal model (no saturation, no modes).

        The learner's whole model, flexible modes included, is
        :func:`nominal_model_from` of the ``ilc_learner`` values.
        """
        return rigid_model_from(self.values['ilc_learner'],
                                self.values['controller']['servo_rate_hz'])

    @property
    def gains(self):
        """Return the controller's PID gains."""
        return gains_from(self.values['controller'])

    @property
    def task(self):
        """Return the controller's task."""
        return task_from(self.values['controller'])

    @property
    def feedforward(self):
        """Return the controller's feedforward spec (without a learned signal)."""
        c = self.values['controller']
        return feedforward_from(c)


def feedforward_from(values, signal=()):
    """
    Return the FeedforwardSpec of a controller parameter dict.

    Raises
    ------
    ValueError
        If the fields do not fit together (theta per basis, log-slope per knot).

    """
    return FeedforwardSpec(mode=values['feedforward.mode'],
                           theta=tuple(values['feedforward.theta']),
                           phi=values['feedforward.phi'], signal=tuple(signal),
                           bases=tuple(values['feedforward.bases']),
                           nonlinearity=values['feedforward.nonlinearity'],
                           knots=tuple(values['feedforward.knots']),
                           log_slopes=tuple(values['feedforward.log_slopes']),
                           coulomb_velocity=values['feedforward.coulomb_velocity'],
                           preview_samples=values.get('feedforward.preview_samples', 0),
                           ripple_period=values.get('feedforward.ripple_period', RIPPLE_PERIOD),
                           inverse=values.get('feedforward.inverse', 'bases'),
                           current_lag=values.get('feedforward.current_lag', 0.0),
                           refine_iterations=values.get('feedforward.refine_iterations', 0))


def gains_from(values):
    """Return PidGains from a controller parameter dict."""
    return PidGains(kp=values['feedback.kp'], ki=values['feedback.ki'],
                    kd=values['feedback.kd'], tau=values['feedback.tau'])


def homing_from(values, sample_time):
    """Return the HomingSpec from a controller parameter dict."""
    return HomingSpec(sample_time=sample_time, threshold=values['homing.threshold'],
                      acceleration=values['homing.acceleration'],
                      settle=values['homing.settle'])


def servo_from(values, sample_time):
    """
    Return the ServoController of a controller parameter dict.

    Parameters
    ----------
    values : dict
        Controller parameters (``feedback.*``, ``u_max``, ``error_limit``,
        ``homing.*``).
    sample_time : float
        Ts [s].

    Returns
    -------
    wirebonder_ff.core.servo.ServoController
        PID feedback (:func:`gains_from`), limits and homing (:func:`homing_from`).

    """
    feedback = DiscreteFeedback.from_gains(gains_from(values), sample_time)
    return ServoController(feedback, values['u_max'], values['error_limit'],
                           homing=homing_from(values, sample_time),
                           delay_samples=values.get('servo.delay_samples', 0))


def rigid_model_from(values, servo_rate_hz=None):
    """
    Return the rigid-body part of the learner's nominal model as PlantParameters.

    Parameters
    ----------
    values : dict
        Learner parameters (``model.mass`` [kg], ``model.motor_constant`` [N/A],
        ``model.damping`` [N s/m]).
    servo_rate_hz : float, optional
        Sample rate of the model [Hz]; default that of PlantParameters (the
        learner replaces it by the controller's rate where it matters).

    Returns
    -------
    wirebonder_ff.core.plant_parameters.PlantParameters
        Rigid body, no saturation, no noise (the flexible modes are left out).

    """
    rate = {} if servo_rate_hz is None else {'servo_rate_hz': servo_rate_hz}
    return PlantParameters(mass=values['model.mass'],
                           motor_constant=values['model.motor_constant'],
                           damping=values['model.damping'], i_max=math.inf, noise_std=0.0,
                           encoder_resolution=0.0, **rate)


def nominal_model_from(values, servo_rate_hz=None):
    """
    Return the learner's nominal linear model from an ilc_learner parameter dict.

    Parameters
    ----------
    values : dict
        Learner parameters (``model.mass`` [kg], ``model.motor_constant`` [N/A],
        ``model.damping`` [N s/m], ``model.flex_frequency_hz`` [Hz],
        ``model.flex_damping`` [-]; the last two may be missing: rigid body;
        ``model.delay_samples``, ``model.current_loop_hz`` [Hz], missing: 0).
    servo_rate_hz : float, optional
        Sample rate of the model [Hz]; default 2000 Hz (the learner replaces it
        by the controller's rate where it matters).

    Returns
    -------
    wirebonder_ff.core.nominal.NominalModel
        Rigid body times the flexible-mode factors.

    Raises
    ------
    ValueError
        If the mode lists differ in length or a frequency is not below Nyquist.

    """
    rate = {} if servo_rate_hz is None else {'servo_rate_hz': servo_rate_hz}
    return NominalModel(mass=values['model.mass'],
                        motor_constant=values['model.motor_constant'],
                        damping=values['model.damping'],
                        flex_frequency_hz=tuple(values.get('model.flex_frequency_hz', ())),
                        flex_damping=tuple(values.get('model.flex_damping', ())),
                        delay_samples=values.get('model.delay_samples', 0),
                        current_loop_hz=values.get('model.current_loop_hz', 0.0), **rate)


def task_from(values, prefix='task.'):
    """Return a TaskSpec from a parameter dict with ``task.*`` entries."""
    return TaskSpec(distances=tuple(values[prefix + 'distances']),
                    accelerations=tuple(values[prefix + 'accelerations']),
                    dwell=values.get(prefix + 'dwell', 0.02),
                    lead=values.get(prefix + 'lead', 0.01),
                    settle=values.get(prefix + 'settle', 0.1))


def config_from_dict(data, source='<dict>'):
    """
    Validate a ``{node: {'ros__parameters': {...}}}`` mapping.

    Unknown nodes and parameters are refused (a typo must not be silently
    ignored); missing ones take their defaults.

    Parameters
    ----------
    data : dict
        Parsed YAML.
    source : str
        Name of the source, for messages.

    Returns
    -------
    Config
        The validated configuration.

    """
    if not isinstance(data, dict):
        raise ValueError(f'{source}: expected a mapping of node names')
    values = {node: node_defaults(node) for node in PARAMETERS}
    for node, block in data.items():
        if node not in PARAMETERS:
            raise ValueError(f'{source}: unknown node {node!r} (known: '
                             f'{", ".join(PARAMETERS)})')
        if not isinstance(block, dict) or set(block) != {'ros__parameters'}:
            raise ValueError(f'{source}: {node} must hold exactly one ros__parameters block')
        params = block['ros__parameters'] or {}
        for name, value in _flatten(params):
            try:
                values[node][name] = check_value(node, name, value)
            except KeyError as err:
                raise ValueError(f'{source}: {err.args[0]}') from None
            except ValueError as err:
                raise ValueError(f'{source}: {err}') from None
    cfg = Config(values)
    rate_p = values['plant_simulator']['servo_rate_hz']
    rate_c = values['controller']['servo_rate_hz']
    if rate_p != rate_c:
        raise ValueError(f'{source}: servo_rate_hz of plant_simulator ({rate_p}) and '
                         f'controller ({rate_c}) differ')
    mode_p, mode_c = values['plant_simulator']['mode'], values['controller']['mode']
    if mode_p != mode_c:
        raise ValueError(f'{source}: mode of plant_simulator ({mode_p}) and controller '
                         f'({mode_c}) differ')
    check_loop_delay(values['plant_simulator'], source)
    d_p = values['plant_simulator']['servo.delay_samples']
    d_c = values['controller']['servo.delay_samples']
    if d_p != d_c:
        raise ValueError(f'{source}: servo.delay_samples of plant_simulator ({d_p}) and '
                         f'controller ({d_c}) differ')
    try:
        cfg.plant, cfg.gains, cfg.task, cfg.feedforward, cfg.nominal_model
        nominal_model_from(values['ilc_learner'], rate_c)
        task_from(values['reproduce'], 'flexibility.')
        task_from(values['reproduce'], 'extrapolation.')
    except ValueError as err:
        raise ValueError(f'{source}: {err}') from None
    return cfg


def check_loop_delay(values, source='parameters'):
    """
    Refuse a loop delay the mode cannot run.

    In realtime a command answers a sample that was already published, so it can
    be applied from the next deadline on at the earliest: ``servo.delay_samples``
    must be >= 1 there (0 is the lockstep loop of before, which has no wall clock).

    Raises
    ------
    ValueError
        If ``mode`` is realtime and ``servo.delay_samples`` is 0.

    """
    if values['mode'] == 'realtime' and values['servo.delay_samples'] < 1:
        raise ValueError(f'{source}: servo.delay_samples = 0 cannot run in realtime: the '
                         'command answering y_k arrives after t_k, so it is applied from '
                         'the next deadline on at the earliest (use >= 1)')


def _flatten(params, prefix=''):
    for key, value in params.items():
        if isinstance(value, dict):
            yield from _flatten(value, f'{prefix}{key}.')
        else:
            yield f'{prefix}{key}', value


def load_config(path):
    """
    Load and validate a configuration file.

    Parameters
    ----------
    path : str or pathlib.Path
        YAML in the ``node: ros__parameters:`` form of ``config/``.

    Returns
    -------
    Config
        The validated configuration.

    """
    with open(path, encoding='utf-8') as handle:
        try:
            data = yaml.safe_load(handle)
        except yaml.YAMLError as err:
            raise ValueError(f'{path}: not valid YAML: {err}') from None
    return config_from_dict(data, str(path))
