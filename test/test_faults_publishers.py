"""
A second publisher on a servo topic: detected, trials refused, the flow resumes by itself.

The node set runs as separate processes; the test process is the intruder (a tool, a
replayed bag, a second plant): it publishes on ``encoder`` (non-finite positions, or
finite ones, with wall-clock stamps) or on ``current_command`` (wall-clock stamps) for a
few seconds. While it does: ``start_trial`` is refused naming the topic, a running trial
is aborted with that reason, ``/diagnostics`` is ERROR naming the topic, every command
stays finite and within ``u_max``. Once it is gone, trials run normally and ``run_ilc``
learns, without a restart.

The first test is the reproduction of the wedged controller: a rejected sample of
another publisher used to move the controller's notion of the plant's time, after
which it "followed a restarted plant" on every heartbeat and the next trial stalled.
"""

import math
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from node_client import config_dict, node_set, write_config
import pytest
from ros_harness import ros_context, spin_until
from sensor_msgs.msg import JointState
from wirebonder_ff.core.feedback import design_pid
from wirebonder_ff.core.parameter_table import node_defaults
from wirebonder_ff.nodes.messages import ns_to_stamp, servo_qos

pytestmark = [pytest.mark.ros, pytest.mark.slow]

U_MAX = node_defaults('controller')['u_max']  # [A]


class Intruder:
    """
    A second publisher on a servo topic, publishing at ``rate`` Hz when polled.

    Parameters
    ----------
    node : rclpy.node.Node
        The test's node.
    topic : str
        ``encoder`` or ``current_command``.
    values : sequence of float
        Cycled through as position[0] (encoder) or effort[0] (current_command).
    mode : str
        QoS of the servo topics (``lockstep`` or ``realtime``).

    """

    def __init__(self, node, topic, values, mode, rate=200.0):
        self.node = node
        self.topic = topic
        self.values = list(values)
        self.pub = node.create_publisher(JointState, topic, servo_qos(mode))
        self.period = 1.0 / rate
        self.sent = 0
        self._next = time.monotonic()

    def poll(self):
        """Publish one message if it is due (stamped with the wall clock)."""
        if self.pub is None or time.monotonic() < self._next:
            return
        self._next += self.period
        msg = JointState()
        msg.name = ['x']
        ns_to_stamp(msg.header.stamp, time.time_ns())
        value = self.values[self.sent % len(self.values)]
        if self.topic == 'encoder':
            msg.position = [value]
        else:
            msg.effort = [value]
        self.pub.publish(msg)
        self.sent += 1

    def close(self):
        """Stop publishing and leave the topic."""
        self.node.destroy_publisher(self.pub)
        self.pub = None


def _statuses(messages, prefix):
    return [(status.level, status.message, {kv.key: kv.value for kv in status.values})
            for msg in messages for status in msg.status if status.name.startswith(prefix)]


def _trigger(client, service, intruder, timeout=30.0):
    """Call a Trigger service while the intruder keeps publishing."""
    from node_client import parse_reply
    future = client.trigger_async(service)
    assert spin_until(client.ros, future.done, timeout, 0.005, intruder.poll), client.logs()
    return future.result().success, parse_reply(future.result().message)


def _while_intruding(client, intruder, seconds):
    end = time.monotonic() + seconds
    spin_until(client.ros, lambda: time.monotonic() >= end, seconds + 5.0, 0.005,
               intruder.poll)


def _start_when_allowed(client, timeout=15.0):
    """Call start_trial until it is accepted (the fault clears by itself); return the reply."""
    deadline = time.monotonic() + timeout
    while True:
        ok, reply = client.trigger('controller/start_trial')
        if ok or time.monotonic() > deadline:
            return ok, reply
        client.spin_for(0.3)


def _wait_record(client, records, trial_id, timeout=30.0):
    def arrived():
        return any(r.meta.get('trial_id') == trial_id for r in records)

    assert client.spin_until(arrived, timeout), client.logs()
    return next(r for r in records if r.meta.get('trial_id') == trial_id)


def _commands(client):
    out = []
    client.node.create_subscription(
        JointState, 'current_command',
        lambda m: out.append(m.effort[0] if len(m.effort) else math.nan), 100)
    return out


def _assert_safe(commands):
    bad = [u for u in commands if not (math.isfinite(u) and abs(u) <= U_MAX)]
    assert commands and not bad, bad[:5]


@pytest.mark.timeout(120)
def test_a_nonfinite_publisher_on_encoder_does_not_wedge_the_lockstep_node_set(tmp_path):
    # NOILC from feedback only (ilc.initial zero): this test is about the flow after the
    # intrusion, and from the nominal feedforward the first NOILC trial's error is mostly
    # the start left by the feedback-only trial before it (the stage 4e-5 m off r[0],
    # still moving), which the next trial does not repeat.
    params = write_config(tmp_path / 'params.yaml',
                          config_dict(learner={'ilc.trials': 2, 'ilc.initial': 'zero'},
                                      controller={'diagnostics_period': 0.2}))
    with ros_context() as ros:
        with node_set(ros, params) as (client, procs):
            diagnostics = client.collect(DiagnosticArray, '/diagnostics')
            records = client.collect_records()
            commands = _commands(client)
            client.spin_for(0.5)
            intruder = Intruder(client.node, 'encoder', [math.nan, math.inf, -math.inf],
                                'lockstep')
            _while_intruding(client, intruder, 1.5)
            ok, reply = _trigger(client, 'controller/start_trial', intruder)
            assert not ok and 'publishers on encoder' in reply['error'], reply
            _while_intruding(client, intruder, 1.5)
            intruder.close()
            ok, reply = _start_when_allowed(client)
            assert ok, f'{reply}\n{client.logs()}'
            record = _wait_record(client, records, reply['trial_id'])
            ok, learned = client.trigger('ilc_learner/run_ilc', timeout=90.0)
            assert ok, f'{learned}\n{client.logs()}'
            controller_log = procs[1].log
    assert intruder.sent > 300
    assert not record.meta['aborted'], record.meta
    assert record.meta['rejected'] == 0, record.meta  # no intruding sample in the trial
    assert len(learned['rms_error']) == 2 and learned['rms_error'][1] < \
        learned['rms_error'][0], learned
    # The rejected samples never moved the plant's time: no "restart" was followed.
    assert 'plant restarted' not in controller_log, controller_log[-3000:]
    _assert_safe(commands)
    statuses = _statuses(diagnostics, 'controller')
    faulty = [s for s in statuses if s[0] == DiagnosticStatus.ERROR]
    assert faulty and 'encoder' in faulty[0][2]['servo_topic_fault'], statuses[-1:]
    assert int(statuses[-1][2]['rejected_samples']) >= 100, statuses[-1]
    assert statuses[-1][2]['servo_topic_fault'] == '', statuses[-1]


@pytest.mark.timeout(120)
def test_foreign_stamps_on_encoder_abort_the_trial_and_the_flow_resumes(tmp_path):
    # A long rest after the move: the trial lasts long enough to be interrupted.
    params = write_config(tmp_path / 'params.yaml', config_dict(
        controller={'diagnostics_period': 0.2, 'task.settle': 4.0}))
    with ros_context() as ros:
        with node_set(ros, params, ('plant_simulator', 'controller')) as (client, procs):
            diagnostics = client.collect(DiagnosticArray, '/diagnostics')
            records = client.collect_records()
            commands = _commands(client)
            client.spin_for(0.5)
            ok, reply = client.trigger('controller/start_trial')
            assert ok, reply
            intruder = Intruder(client.node, 'encoder', [0.0, 0.003], 'lockstep')
            aborted = _wait_record(client, records, reply['trial_id'])
            _while_intruding(client, intruder, 1.0)
            ok, refused = _trigger(client, 'controller/start_trial', intruder)
            _while_intruding(client, intruder, 1.0)
            intruder.close()
            ok_after, reply = _start_when_allowed(client)
            assert ok_after, f'{reply}\n{client.logs()}'
            record = _wait_record(client, records, reply['trial_id'])
            assert all(p.running() for p in procs), client.logs()
    assert aborted.meta['aborted'], aborted.meta
    assert 'encoder' in aborted.meta['abort_reason'], aborted.meta
    assert not ok and 'encoder' in refused['error'], refused
    assert not record.meta['aborted'], record.meta
    _assert_safe(commands)
    statuses = _statuses(diagnostics, 'controller')
    assert any(s[0] == DiagnosticStatus.ERROR and 'encoder' in s[1] for s in statuses)
    assert statuses[-1][2]['servo_topic_fault'] == '', statuses[-1]
    print('aborted:', aborted.meta['abort_reason'], '| refused:', refused['error'])


@pytest.mark.timeout(120)
def test_a_second_publisher_on_current_command_is_refused_and_never_applied(tmp_path):
    gains = design_pid(0.9, 15.0, 30.0)  # for 1 kHz (test_nodes_realtime.py)
    common = {'mode': 'realtime', 'servo_rate_hz': 1000.0, 'diagnostics_period': 0.25}
    params = write_config(tmp_path / 'params.yaml', config_dict(plant=common, controller=dict(
        common, **{'feedback.kp': gains.kp, 'feedback.ki': gains.ki,
                   'feedback.kd': gains.kd, 'feedback.tau': gains.tau, 'error_limit': 0.01})))
    with ros_context() as ros:
        with node_set(ros, params, ('plant_simulator', 'controller')) as (client, procs):
            diagnostics = client.collect(DiagnosticArray, '/diagnostics')
            records = client.collect_records()
            client.spin_for(1.0)
            intruder = Intruder(client.node, 'current_command', [U_MAX, -U_MAX], 'realtime')
            _while_intruding(client, intruder, 1.5)
            ok, refused = _trigger(client, 'controller/start_trial', intruder)
            _while_intruding(client, intruder, 0.5)
            intruder.close()
            ok_after, reply = _start_when_allowed(client)
            assert ok_after, f'{reply}\n{client.logs()}'
            record = _wait_record(client, records, reply['trial_id'])
            client.spin_for(0.6)
            assert all(p.running() for p in procs), client.logs()
    assert not ok and 'publishers on current_command' in refused['error'], refused
    assert not record.meta['aborted'], record.meta
    plant = _statuses(diagnostics, 'plant_simulator')
    faulty = [s for s in plant if s[0] == DiagnosticStatus.ERROR]
    assert faulty and 'current_command' in faulty[0][1], plant[-1:]
    # Every intruding command was recognised by its stamp and never applied.
    assert int(plant[-1][2]['foreign_commands']) > 0, \
        (plant[-1], intruder.sent)
    assert plant[-1][0] != DiagnosticStatus.ERROR, plant[-1]
