"""
Node parameters: declared from the core table, validated per request, as messages.

Parameters are declared from :data:`wirebonder_ff.core.parameter_table.PARAMETERS` with
descriptors (description and range) and validated in one on-set callback per
node that refuses a whole request, with a reason naming the parameter, the value
and the allowed range, before anything is applied. :func:`parameter_message`
and :func:`parameter_value` are the one conversion between Python values and
rcl_interfaces messages (the learner setting the controller's parameters, the
node driver setting the learner's).
"""

import math

import numpy as np
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType, SetParametersResult)
from rclpy.parameter import Parameter, parameter_value_to_python

from ..core.parameter_table import check_value, PARAMETERS

__all__ = ['declare_from_table', 'parameter_values', 'ParameterGuard', 'check_overrides',
           'parameter_message', 'parameter_value']

_ALWAYS_READ_ONLY = {
    'plant_simulator': {'mode', 'servo_rate_hz', 'realtime_priority', 'mass',
                        'motor_constant', 'damping', 'i_max', 'noise_std',
                        'encoder_resolution', 'flex_frequency_hz', 'flex_damping', 'seed',
                        'brake_damping', 'saturation.shape', 'saturation.table_current',
                        'saturation.table_force', 'friction.coulomb',
                        'friction.smoothing_velocity', 'force_ripple.amplitude',
                        'force_ripple.period', 'force_ripple.phase',
                        'current_loop.bandwidth_hz', 'delay_samples',
                        'servo.delay_samples'},
    'controller': {'mode', 'servo_rate_hz', 'realtime_priority', 'servo.delay_samples',
                   'servo.continuation_samples'},
}


def _descriptor(table, spec):
    read_only = spec.name in _ALWAYS_READ_ONLY.get(table, ())
    text = spec.description
    if spec.choices:
        text += f' ({" | ".join(spec.choices)})'
    desc = ParameterDescriptor(description=text, read_only=read_only)
    default = spec.default
    if isinstance(default, list) and not default:
        # rclpy types an empty list as a byte array and then refuses doubles: let
        # the type follow the value (check_value still requires a list of doubles).
        desc.dynamic_typing = True
    if isinstance(default, bool) or isinstance(default, (str, list)):
        if isinstance(default, list) and math.isfinite(spec.low):
            desc.additional_constraints = f'each value in [{spec.low:g}, {spec.high:g}], ' \
                f'at most {spec.max_length} values'
        return desc
    if isinstance(default, int):
        desc.integer_range = [IntegerRange(from_value=int(spec.low), to_value=int(spec.high),
                                           step=1)]
    elif math.isfinite(spec.low) and math.isfinite(spec.high):
        desc.floating_point_range = [FloatingPointRange(from_value=float(spec.low),
                                                        to_value=float(spec.high), step=0.0)]
    return desc


def declare_from_table(node, table):
    """
    Declare every parameter of a node from the core table.

    Parameters
    ----------
    node : rclpy.node.Node
        The node.
    table : str
        Key of :data:`PARAMETERS` (``plant_simulator``, ``controller``, ``ilc_learner``).

    Returns
    -------
    dict
        ``{name: value}`` after overrides from ``--params-file`` / ``-p``.

    Raises
    ------
    ValueError
        If an override is invalid (the node must not start with it).

    """
    values = {}
    for spec in PARAMETERS[table]:
        param = node.declare_parameter(spec.name, spec.default, _descriptor(table, spec))
        values[spec.name] = check_value(table, spec.name, _plain(param.value))
    return values


def _plain(value):
    if isinstance(value, (list, tuple)) or hasattr(value, 'tolist'):
        return list(value)
    return value


def parameter_values(params):
    """Return ``{name: plain value}`` of a list of rclpy Parameters."""
    return {p.name: _plain(p.value) for p in params}


class ParameterGuard:
    """
    The on-set callback of a node: validate a whole request, then hand it on.

    Parameters
    ----------
    node : rclpy.node.Node
        The node.
    table : str
        Key of :data:`PARAMETERS`.
    values : dict
        The node's current values; updated in place on success.
    check : callable, optional
        ``check(candidate_values) -> None`` raising ValueError for cross-parameter
        problems (e.g. a task that does not build).
    applied : callable, optional
        ``applied(changed_names)`` after a successful change.

    """

    def __init__(self, node, table, values, check=None, applied=None):
        self.node = node
        self.table = table
        self.values = values
        self.check = check
        self.applied = applied
        self._pending_changed = ()
        node.add_on_set_parameters_callback(self._on_set)
        node.add_post_set_parameters_callback(self._post_set)

    def _on_set(self, params):
        names = {spec.name for spec in PARAMETERS[self.table]}
        candidate = dict(self.values)
        try:
            for p in params:
                if p.name not in names:
                    continue  # e.g. use_sim_time: rclpy's own
                candidate[p.name] = check_value(self.table, p.name, _plain(p.value))
            if self.check is not None:
                self.check(candidate)
        except ValueError as err:
            self.node.get_logger().warning(f'parameter change refused: {err}')
            return SetParametersResult(successful=False, reason=str(err))
        self._candidate = candidate
        self._pending_changed = tuple(p.name for p in params if p.name in names)
        return SetParametersResult(successful=True)

    def _post_set(self, params):
        changed = self._pending_changed
        if changed:
            self.values.update({k: self._candidate[k] for k in changed})
            if self.applied is not None:
                self.applied(changed)
        self._pending_changed = ()


def check_overrides(node, table, extra=()):
    """
    Warn about parameters in ``--params-file`` / ``-p`` that the node does not have.

    rclpy ignores an override for a parameter that is never declared; a typo in
    a configuration file must not go unnoticed. It is a warning, not a refusal,
    because wildcard blocks (``/**:``) and process-wide ``-p`` legitimately carry
    other nodes' parameters.

    Returns
    -------
    list of str
        The unknown names.

    """
    known = {spec.name for spec in PARAMETERS[table]} | set(extra) | {'use_sim_time'}
    unknown = sorted(set(node._parameter_overrides) - known)
    if unknown:
        node.get_logger().warning(
            f'ignoring parameter(s) this node does not have: {", ".join(unknown)} '
            '(a typo? fine if they belong to another node of a wildcard block)')
    return unknown


def _uniform(items, kind):
    return all(isinstance(v, kind) and (kind is bool or not isinstance(v, bool)) for v in items)


def parameter_message(name, value):
    """
    Build an rcl_interfaces/Parameter message from a Python value.

    Parameters
    ----------
    name : str
        Parameter name, e.g. ``feedforward.theta``.
    value : bool, int, float, str, list, tuple or numpy.ndarray
        The value; its Python type gives the parameter type (bool, integer,
        double, string, or a list of one of them). Numpy scalars become
        Python scalars; numpy arrays, tuples, empty lists and lists of mixed
        numbers become double arrays (lists of Python floats).

    Returns
    -------
    rcl_interfaces.msg.Parameter
        The message, built by ``rclpy.parameter.Parameter(...).to_parameter_msg()``.

    Raises
    ------
    TypeError
        If the value has no parameter type (e.g. None, a dict).
    ValueError
        If an array element is not a number.

    """
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, (list, tuple, np.ndarray)):
        items = [v.item() if isinstance(v, np.generic) else v for v in value]
        if isinstance(value, list) and items and any(_uniform(items, kind)
                                                     for kind in (bool, int, str)):
            return Parameter(name, value=items).to_parameter_msg()
        return Parameter(name, Parameter.Type.DOUBLE_ARRAY,
                         [float(v) for v in items]).to_parameter_msg()
    if value is None:
        raise TypeError(f'parameter {name}: None is not a parameter value')
    return Parameter(name, value=value).to_parameter_msg()


def parameter_value(pv):
    """
    Return the Python value of an rcl_interfaces/ParameterValue (inverse of parameter_message).

    Parameters
    ----------
    pv : rcl_interfaces.msg.ParameterValue
        The value, e.g. from a GetParameters response.

    Returns
    -------
    bool, int, float, str or list
        The value; arrays as lists.

    Raises
    ------
    ValueError
        If the value is not set or of an unknown type.

    """
    if pv.type == ParameterType.PARAMETER_NOT_SET:
        raise ValueError('the parameter is not set')
    try:
        return parameter_value_to_python(pv)
    except RuntimeError as err:
        raise ValueError(str(err)) from None
