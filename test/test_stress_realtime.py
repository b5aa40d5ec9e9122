"""
CPU stress: two busy-looping processes beside the realtime node set for a whole run_ilc.

Plant and controller run in realtime (2 kHz with the default gains, and 1 kHz with gains
designed for 1 kHz as test/test_nodes_realtime.py does), the learner runs one run_ilc
of five trials of the short task while two ``while True: pass`` processes (started and
ended by their pid) compete for the two cores. The test watches ``current_command``:
every command is finite and within ``u_max``; the call either learns or fails with a
reason, and trials it did not learn from say why; no node exits; the plant's dynamic
brake (``command_timeouts``) engages only if commands really stopped: the longest gap
the test saw between two commands (never shorter than the plant's) reached
``command_timeout``. ``scripts/soak.py --mode realtime --stress 2`` prints the figures.
"""

import math
import subprocess
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray
from node_client import config_dict, node_set, write_config
import pytest
from ros_harness import ros_context
from sensor_msgs.msg import JointState
from wirebonder_ff.core.feedback import design_pid
from wirebonder_ff.core.parameter_table import node_defaults
from wirebonder_ff.nodes.messages import servo_qos

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def _config(rate):
    common = {'mode': 'realtime', 'servo_rate_hz': rate, 'diagnostics_period': 0.5}
    controller = dict(common)
    if rate < 2000.0:
        gains = design_pid(0.9, 15.0, 30.0)
        controller.update({'feedback.kp': gains.kp, 'feedback.ki': gains.ki,
                           'feedback.kd': gains.kd, 'feedback.tau': gains.tau})
    return config_dict(plant=common, controller=controller, learner={'ilc.trials': 5})


@pytest.mark.timeout(60)
@pytest.mark.parametrize('rate', [2000.0, 1000.0])
def test_two_busy_loops_beside_the_realtime_node_set_for_a_run_ilc(tmp_path, rate):
    u_max = node_defaults('controller')['u_max']
    timeout = node_defaults('plant_simulator')['command_timeout']
    params = write_config(tmp_path / 'params.yaml', _config(rate))
    arrivals, values, plant = [], [], {}
    with ros_context() as ros:
        with node_set(ros, params) as (client, procs):
            client.node.create_subscription(
                JointState, 'current_command', lambda m: (arrivals.append(time.monotonic()),
                                                          values.append(m.effort[0] if len(
                                                              m.effort) else math.nan)),
                servo_qos('realtime'))

            def diagnostics(msg):
                for status in msg.status:
                    if status.name.startswith('plant_simulator'):
                        plant.update({kv.key: kv.value for kv in status.values})

            client.node.create_subscription(DiagnosticArray, '/diagnostics', diagnostics, 10)
            busy = [subprocess.Popen([sys.executable, '-c', 'while True: pass'])
                    for _ in range(2)]
            try:
                ok, reply = client.trigger('ilc_learner/run_ilc', timeout=45.0)
            finally:
                for proc in busy:
                    proc.kill()
                    proc.wait(timeout=5.0)
            client.spin_for(1.2)  # the plant's diagnostics after the call
            assert all(p.running() for p in procs), client.logs()
    assert values, 'no command seen'
    bad = [u for u in values if not (math.isfinite(u) and abs(u) <= u_max)]
    assert not bad, bad[:5]
    assert ok or reply.get('error'), reply  # learned, or refused with a reason
    for event in reply.get('events') or []:
        assert 'not learned from' in event or 'rolled back' in event or 'kept' in event, event
    gap = max(b - a for a, b in zip(arrivals, arrivals[1:]))
    assert plant, 'no plant diagnostics'
    timeouts = int(plant['command_timeouts'])
    assert timeouts == 0 or gap >= timeout, (timeouts, gap)
    print(f'{rate:g} Hz: run_ilc ok={ok}, rms {reply.get("rms_error")}, events '
          f'{reply.get("events")}, error {reply.get("error")}; {len(values)} commands seen, '
          f'max |u| {max(abs(u) for u in values):.3g} A, longest gap {gap * 1e3:.1f} ms; '
          f'plant: command_timeouts {timeouts}, late {plant.get("late_samples")}, '
          f'missed {plant.get("missed_samples")} of {plant.get("sample")}')
