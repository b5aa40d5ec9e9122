"""
Parameters: invalid values are refused with a reason and nothing changes.

Through ``/<node>/set_parameters`` (what ``ros2 param set`` calls) every refused value
must give ``successful == False`` with a reason that names the parameter, and
``/<node>/get_parameters`` must still show the old value. Values that are only
valid together (task lengths, an ``ilc`` signal as long as the task) may instead
be refused by the next ``start_trial``, which then runs nothing. A node started
with an invalid value in its params file must exit non-zero with a message naming it.
"""

import subprocess

from node_client import config_dict, node_command, node_set, parameter_msg, write_config
import pytest
from rclpy.parameter import Parameter
from ros_harness import launched, ros_context
from wirebonder_ff.core.config import config_from_dict
from wirebonder_ff.core.simulated_backend import SimulationBackend

pytestmark = [pytest.mark.ros, pytest.mark.slow]

DOUBLE_ARRAY = Parameter.Type.DOUBLE_ARRAY


def _refused(client, node, param, name):
    """Set one parameter; assert it is refused with a reason naming ``name``."""
    (result,) = client.set_parameters(node, [param])
    assert not result.successful, f'{node} accepted {name} = {param.value}'
    assert name in result.reason, f'reason does not name {name}: {result.reason!r}'
    return result.reason


def _refused_at_set_or_start(client, values, name, restore):
    """
    Refused through set_parameters, or accepted and then refused by start_trial.

    Either way the reason names ``name``; afterwards the controller parameters are
    set back to ``restore`` (a ``{name: value}`` of every parameter changed).
    """
    results = client.set_parameters('controller', values)
    refused = [r.reason for r in results if not r.successful]
    if refused:
        assert name in refused[0], f'reason does not name {name}: {refused[0]!r}'
        reason = refused[0]
    else:
        ok, reply = client.trigger('controller/start_trial')
        assert not ok, f'start_trial ran with {values}: {reply}'
        assert name in reply['error'], f'reason does not name {name}: {reply}'
        reason = f'start_trial: {reply["error"]}'
    client.set_ok('controller', {k: restore[k] for k in values})
    return reason


@pytest.mark.timeout(120)
def test_invalid_parameters_are_refused_and_nothing_changes(tmp_path):
    data = config_dict()
    params = write_config(tmp_path / 'params.yaml', data)
    n = SimulationBackend(config_from_dict(data)).reference.size
    ctrl = ['u_max', 'feedforward.mode', 'task.distances', 'task.accelerations',
            'feedforward.theta', 'feedforward.signal', 'feedforward.phi', 'feedforward.bases',
            'feedforward.nonlinearity', 'feedforward.knots', 'feedforward.log_slopes']
    with ros_context() as ros:
        with node_set(ros, params) as (client, _):
            before = client.get_parameters('controller', ctrl)
            plant_before = client.get_parameters('plant_simulator', ['mass'])
            learner_before = client.get_parameters('ilc_learner', ['ilc.wf_relative'])
            cases = [
                ('controller', parameter_msg('u_max', -1.0), 'u_max'),
                ('controller', parameter_msg('u_max', 0.0), 'u_max'),
                ('controller', parameter_msg('u_max', float('nan')), 'u_max'),
                ('controller', parameter_msg('feedforward.mode', 'bogus'), 'feedforward.mode'),
                ('controller', parameter_msg('task.distances', [], DOUBLE_ARRAY),
                 'task.distances'),
                ('controller', parameter_msg('task.distances', [0.01, -0.01]),
                 'task.distances'),
                ('controller', parameter_msg('task.accelerations', [50.0, 0.0]),
                 'task.accelerations'),
                ('controller', parameter_msg('feedforward.theta', [0.1] * 8),
                 'feedforward.theta'),  # more than the 7 bases there are
                ('controller', parameter_msg('feedforward.bases', ['velocity', 'mass']),
                 'feedforward.bases'),
                ('controller', parameter_msg('feedforward.bases', ['velocity', 'velocity']),
                 'feedforward.bases'),
                ('controller', parameter_msg('feedforward.nonlinearity', 'cubic'),
                 'feedforward.nonlinearity'),
                ('controller', parameter_msg('feedforward.knots', [2.0, 1.0]),
                 'feedforward.knots'),
                ('controller', parameter_msg('feedforward.coulomb_velocity', 0.0),
                 'feedforward.coulomb_velocity'),
                ('ilc_learner', parameter_msg('fit.candidates', ['paper', 'velocity:cubic']),
                 'fit.candidates'),
                ('controller', parameter_msg('feedforward.phi', -2.0), 'feedforward.phi'),
                ('ilc_learner', parameter_msg('ilc.wf_relative', 0.0), 'ilc.wf_relative'),
                ('plant_simulator', parameter_msg('mass', 2.0), 'mass'),  # read-only
            ]
            reasons = []
            for node, param, name in cases:
                reasons.append((node, param.name, _refused(client, node, param, name)))
            # An int for a double: rclpy's own type check refuses it before the node's
            # callback runs; its reason names the types, not the parameter.
            (result,) = client.set_parameters('controller', [parameter_msg('u_max', 5)])
            assert not result.successful and 'type' in result.reason, result.reason
            # Not half-applied: a request with one bad value changes nothing.
            (result,) = client.set_parameters(
                'controller', {'u_max': 5.0, 'feedforward.mode': 'bogus'}, atomically=True)
            assert not result.successful and 'feedforward.mode' in result.reason
            assert client.get_parameters('controller', ctrl) == before
            assert client.get_parameters('plant_simulator', ['mass']) == plant_before
            assert client.get_parameters('ilc_learner', ['ilc.wf_relative']) == learner_before

            # Values that only fit together (task lengths, an ilc signal as long as the
            # task) are refused when set, or (ros2 param set sets one at a time) by the
            # next start_trial, which then runs nothing.
            records = client.collect_records()
            late = [
                ({'feedforward.mode': 'ilc'}, 'feedforward.signal'),  # the 1-sample default
                ({'task.distances': [0.01, 0.01]}, 'task.distances'),  # 2 distances, 1 acc.
                ({'feedforward.theta': [0.1, 0.06, 1.0]}, 'feedforward.theta'),  # 2 bases
                ({'feedforward.bases': ['velocity', 'acceleration', 'coulomb']},
                 'feedforward.bases'),  # 2 thetas
                ({'feedforward.nonlinearity': 'monotone', 'feedforward.knots': [1.0, 2.0]},
                 'feedforward.log_slopes'),  # 1 log-slope
            ]
            signal = [0.001 * k for k in range(n)]
            for values, name in late:
                reasons.append(('controller', values, _refused_at_set_or_start(
                    client, values, name, restore=before)))
            client.set_ok('controller', {'feedforward.signal': signal,
                                         'feedforward.mode': 'ilc'})
            with_signal = dict(before, **{'feedforward.signal': signal,
                                          'feedforward.mode': 'ilc'})
            for values, name in [({'feedforward.signal': signal + [0.0]}, 'feedforward.signal'),
                                 ({'task.accelerations': [30.0]}, 'feedforward.signal')]:
                reasons.append(('controller', sorted(values), _refused_at_set_or_start(
                    client, values, name, restore=with_signal)))
            assert client.get_parameters('controller', ctrl) == with_signal
            client.spin_for(0.3)
            assert records == [], 'a refused start_trial ran a trial'

            # Valid changes are accepted and take effect at the next trial.
            client.set_ok('controller', {'feedforward.mode': 'none',
                                         'task.accelerations': [30.0]})
            assert client.get_parameters('controller', ['task.accelerations']) == \
                {'task.accelerations': [30.0]}
            ok, reply = client.trigger('controller/start_trial')
            assert ok, reply
            longer = dict(data['controller']['ros__parameters'], **{'task.accelerations':
                                                                    [30.0]})
            expect = SimulationBackend(config_from_dict(
                config_dict(controller=longer))).reference.size
            assert reply['samples'] == expect > n
    for node, what, reason in reasons:
        print(node, what, '->', reason)


# A value outside a descriptor range, or of the wrong type, fails inside rclpy's
# Range and type refusals come from rclpy's declare_parameter as InvalidParameter*
# exceptions (ParameterException), the others from our table as ValueError: both must
# end in 'cannot start' with the reason, never a traceback.


@pytest.mark.timeout(60)
@pytest.mark.parametrize('executable, node, name, value', [
    ('controller', 'controller', 'u_max', -5.0),          # outside the range
    ('controller', 'controller', 'u_max', 5),             # an int for a double
    ('controller', 'controller', 'feedforward.mode', 'bogus'),  # not a choice
    ('controller', 'controller', 'task.distances', [0.01, -0.02]),
    ('controller', 'controller', 'feedforward.theta', [1.0, 2.0, 3.0]),
    ('plant_simulator', 'plant_simulator', 'i_max', 0.0),
    ('ilc_learner', 'ilc_learner', 'ilc.wf_relative', 0.0),
    ('bringup', 'controller', 'u_max', -5.0),
])
def test_invalid_params_file_value_stops_the_node(tmp_path, executable, node, name, value):
    key = {'controller': 'controller', 'plant_simulator': 'plant',
           'ilc_learner': 'learner'}[node]
    params = write_config(tmp_path / 'params.yaml', config_dict(**{key: {name: value}}))
    with ros_context() as ros:
        with launched([node_command(executable, params)], ros.env) as (proc,):
            try:
                proc.popen.wait(timeout=40.0)
            except subprocess.TimeoutExpired:
                pytest.fail(f'{executable} kept running with {name} = {value!r}\n{proc.log}')
    out = proc.stdout + proc.stderr
    assert proc.returncode == 1, out
    assert name in out, out
    shown = str(value[-1] if isinstance(value, list) else value)
    assert shown in out, out
    assert 'Traceback' not in out, out
    assert 'cannot start' in out, out
