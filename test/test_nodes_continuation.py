"""
Commands sent ahead, through the realtime plant: a late sample gets the continuation.

The plant_simulator runs as its own process on the wall clock (1 kHz, loop delay 2).
The test node answers its encoder samples with commands whose ``effort[1:]`` is the
continuation of a known signal ``g(k)``, and answers only half of them (five in a row,
then five not). The plant reports in ``effort[0]`` of sample k the current it applied
over ``[t_k-1, t_k]``, the command for sample ``k - 1 - d``: with the continuation that
is ``g(k - 1 - d)`` whether or not that command came; held (no continuation sent) it is
the last command that came.
"""

import math

from diagnostic_msgs.msg import DiagnosticArray
from node_client import config_dict, node_set, write_config
import numpy as np
import pytest
from ros_harness import ros_context
from sensor_msgs.msg import JointState
from wirebonder_ff.nodes.messages import servo_qos, stamp_to_ns

pytestmark = [pytest.mark.ros, pytest.mark.slow]

RATE_HZ = 1000.0
DELAY = 2
AHEAD = 12


def g(k):
    """Return the command signal at sample k [A]: a small saw tooth (the stage jiggles)."""
    return 1e-3 * ((k % 100) - 50)


def _run(tmp_path, ahead):
    common = {'mode': 'realtime', 'servo_rate_hz': RATE_HZ, 'servo.delay_samples': DELAY,
              'diagnostics_period': 0.5, 'command_timeout': 0.05}
    params = write_config(tmp_path / 'params.yaml', config_dict(plant=common))
    period_ns = int(round(1e9 / RATE_HZ))
    applied = {}  # sample index -> the current the plant reports applied before it
    with ros_context() as ros:
        with node_set(ros, params, ('plant_simulator',)) as (client, procs):
            pub = client.node.create_publisher(JointState, '/current_command',
                                               servo_qos('realtime'))
            diagnostics = client.collect(DiagnosticArray, '/diagnostics')
            msg = JointState()
            msg.name = ['x']

            def on_encoder(sample):
                k = stamp_to_ns(sample.header.stamp) // period_ns
                if len(sample.effort):
                    applied[k] = sample.effort[0]
                if k % 10 >= 5:
                    return  # not answered: late for the plant
                msg.header.stamp = sample.header.stamp
                msg.effort = [g(k)] + [g(k + i) for i in range(1, ahead + 1)]
                pub.publish(msg)

            client.node.create_subscription(JointState, '/encoder', on_encoder,
                                            servo_qos('realtime'))
            client.spin_for(4.0)
            assert all(p.running() for p in procs), client.logs()
    continued = [int(v['continued_samples']) for m in diagnostics for s in m.status
                 if s.name.startswith('plant_simulator')
                 for v in [{kv.key: kv.value for kv in s.values}]]
    return applied, continued


def _matches(applied):
    """Fraction of the samples whose applied current is g of its command's sample."""
    ks = [k for k in sorted(applied) if k > 200]  # after start-up
    return np.mean([math.isclose(applied[k], g(k - 1 - DELAY), abs_tol=1e-12) for k in ks])


@pytest.mark.timeout(120)
def test_late_samples_get_the_continuation_of_the_newest_command(tmp_path):
    applied, continued = _run(tmp_path, AHEAD)
    print(f'continued: {_matches(applied):.4f} of {len(applied)} samples match, '
          f'{continued[-1] if continued else None} continued')
    assert len(applied) > 2000
    # Half the samples are never answered; the continuation covers them (and those the
    # test node answered too late): all but a few samples (start-up, stalls of this
    # shared machine beyond AHEAD samples) get g of their own sample.
    assert _matches(applied) > 0.9, _matches(applied)
    assert continued and continued[-1] > 0.4 * len(applied), continued


@pytest.mark.timeout(120)
def test_without_a_continuation_the_newest_command_is_held(tmp_path):
    applied, continued = _run(tmp_path, 0)
    print(f'held: {_matches(applied):.4f} of {len(applied)} samples match')
    # The answered half (and some late ones) match; the unanswered half holds g of the
    # fifth sample before: far from 0.9.
    assert 0.3 < _matches(applied) < 0.7, _matches(applied)
    assert continued and continued[-1] == 0
