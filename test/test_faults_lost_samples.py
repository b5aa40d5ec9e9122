"""
Lost samples: a relay process between plant and controller drops messages.

The plant publishes on ``encoder_raw`` (``-r encoder:=encoder_raw``) and/or the
controller on ``current_command_raw``; a relay process (the inline script :data:`RELAY`,
run with this interpreter) forwards them to the names the other side listens on and
drops a seeded random 5 % of them (10 % in the realtime encoder test).
In realtime the relay runs under SCHED_FIFO like the
servo processes (a network does not wait for CPU time; on the normal scheduler behind
them, a realtime trial here once aborted at the error limit, most likely from its delays).

- lockstep, both directions: the plant's heartbeat republishes the sample it waits on
  (the controller answers a repeated stamp again), so a lost encoder sample or command
  only costs time: every trial completes with ``meta['lost'] == 0``, and run_ilc gives
  the offline core's trials number for number.
- realtime (1 kHz), encoder: the controller counts the stamps it never saw in
  ``meta['lost']`` (the relay's drops: the servo queue of 16 loses nothing itself);
  ``ilc_learner`` learns from no
  trial above ``ilc.max_bad_fraction`` and fails run_ilc with the reason after three in
  a row (which trials are learned from: test_faults_learner_node.py).
- realtime, commands: the plant counts every sample whose command was dropped as late
  (``late_samples`` >= the relay's drops, ``missed_samples``), reports WARN, and keeps
  its rate.
"""

import re
import sys

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from node_client import config_dict, node_command, NodeClient, write_config
import pytest
from ros_harness import launched, ros_context
from wirebonder_ff.core.config import config_from_dict
from wirebonder_ff.core.feedback import design_pid
from wirebonder_ff.core.learning import FeedforwardLearner
from wirebonder_ff.core.simulated_backend import SimulationBackend

pytestmark = [pytest.mark.ros, pytest.mark.slow]

RELAY = r"""
import random
import sys
import time

import rclpy
from rclpy.executors import ExternalShutdownException
from sensor_msgs.msg import JointState
from wirebonder_ff.nodes.executors import realtime_scheduling
from wirebonder_ff.nodes.messages import servo_qos

mode, fraction, seed = sys.argv[1], float(sys.argv[2]), int(sys.argv[3])
pairs = [arg.split(':') for arg in sys.argv[4:]]
rclpy.init()
node = rclpy.create_node('relay')
if mode == 'realtime':  # the network's stand-in keeps up with the servo processes
    realtime_scheduling(node, 50)
qos = servo_qos(mode)
rng = random.Random(seed)
counts = {}


def relay(src, dst):
    pub = node.create_publisher(JointState, dst, qos)
    counts[src] = [0, 0]

    def forward(msg):
        if rng.random() < fraction:
            counts[src][1] += 1
        else:
            counts[src][0] += 1
            pub.publish(msg)
    node.create_subscription(JointState, src, forward, qos)


for src, dst in pairs:
    relay(src, dst)


def report():
    text = ' '.join(f'{src}={fwd}/{drop}' for src, (fwd, drop) in counts.items())
    print(f'relay {time.time():.3f} {text}', flush=True)


node.create_timer(0.25, report)
print('relay ready', flush=True)
try:
    rclpy.spin(node)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
except RuntimeError:  # a message taken while SIGINT shuts the context down
    pass
report()
"""
"""Relay process: ``MODE FRACTION SEED SRC:DST ...``; prints forwarded/dropped counts."""

DROP = 0.05
ENCODER = 'encoder_raw:encoder'
COMMAND = 'current_command_raw:current_command'


def relay_counts(text):
    """Return ``[(unix time, {source topic: (forwarded, dropped)})]`` of a relay's output."""
    out = []
    for line in text.splitlines():
        match = re.match(r'relay (\S+) (.*)$', line)
        if match:
            counts = {m[0]: (int(m[1]), int(m[2]))
                      for m in re.findall(r'(\S+)=(\d+)/(\d+)', match[2])}
            out.append((float(match[1]), counts))
    return out


def _statuses(messages, prefix):
    """Return ``[(stamp [s], {key: value, 'level': name})]`` of the matching statuses."""
    levels = {DiagnosticStatus.OK: 'OK', DiagnosticStatus.WARN: 'WARN',
              DiagnosticStatus.ERROR: 'ERROR', DiagnosticStatus.STALE: 'STALE'}
    return [(msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec,
             dict({kv.key: kv.value for kv in status.values}, level=levels[status.level]))
            for msg in messages for status in msg.status if status.name.startswith(prefix)]


def _start(ros, params, mode, pairs, learner=True, drop=None):
    """Start the plant and controller (remapped to the relay), the learner and the relay."""
    remap = {src.split(':')[0]: ['-r', f'{src.split(":")[1]}:={src.split(":")[0]}']
             for src in pairs}
    cmds = [node_command('plant_simulator', params, remap.get('encoder_raw', [])),
            node_command('controller', params, remap.get('current_command_raw', []))]
    names = ['plant_simulator', 'controller']
    if learner:
        cmds.append(node_command('ilc_learner', params))
        names.append('ilc_learner')
    cmds.append([sys.executable, '-c', RELAY, mode, str(DROP if drop is None else drop), '3']
                + list(pairs))
    return launched(cmds, ros.env, names=names + ['relay'])


@pytest.mark.timeout(90)
def test_lockstep_heartbeat_recovers_lost_samples_and_commands(tmp_path):
    data = config_dict(plant={'heartbeat': 0.02}, learner={'ilc.trials': 3})
    params = write_config(tmp_path / 'params.yaml', data)
    with ros_context() as ros:
        with _start(ros, params, 'lockstep', [ENCODER, COMMAND]) as procs:
            procs[3].wait_for_output('relay ready', 30.0)
            client = NodeClient(ros, procs=procs)
            client.wait_for_nodes(['plant_simulator', 'controller', 'ilc_learner'])
            records = client.collect_records()
            ok, reply = client.trigger('ilc_learner/run_ilc', timeout=60.0)
            assert ok, f'{reply}\n{client.logs()}'
            assert client.spin_until(lambda: len(records) >= 3, 10.0)
            client.spin_for(0.3)
            relay_log = procs[3].stdout
    counts = relay_counts(relay_log)[-1][1]
    assert counts['encoder_raw'][1] >= 5 and counts['current_command_raw'][1] >= 5, counts
    for record in records:
        meta = record.meta
        assert meta['lost'] == 0 and meta['rejected'] == 0 and not meta['aborted'], meta
        assert record.signals.shape[1] == meta['samples']
    # Nothing was lost: the trials are those of the offline core, number for number.
    rms, events = expected_events(data, 3)
    assert reply['rms_error'] == pytest.approx(rms, rel=1e-7), (reply, rms)
    assert reply['events'] == events
    print('dropped (forwarded/dropped)', counts, 'run_ilc', reply['seconds'], 's')


def expected_events(data, trials):
    """Rms errors and events of run_ilc by the offline core on the same configuration."""
    config = config_from_dict(data)
    learner = FeedforwardLearner.from_parameters(config['ilc_learner'],
                                                 config['controller']['servo_rate_hz'])
    rms = learner.run_ilc(SimulationBackend(config), trials)
    return rms, learner.events


def _realtime_config(learner=None):
    common = {'mode': 'realtime', 'servo_rate_hz': 1000.0, 'diagnostics_period': 0.25}
    gains = design_pid(0.9, 15.0, 30.0)  # the default gains are for 2 kHz
    controller = dict(common, **{'feedback.kp': gains.kp, 'feedback.ki': gains.ki,
                                 'feedback.kd': gains.kd, 'feedback.tau': gains.tau,
                                 'error_limit': 0.01})
    return config_dict(plant=common, controller=controller, learner=learner)


@pytest.mark.timeout(90)
def test_realtime_lost_samples_are_counted_and_not_learned_from(tmp_path):
    data = _realtime_config({'ilc.trials': 3, 'trial_timeout': 10.0})
    params = write_config(tmp_path / 'params.yaml', data)
    with ros_context() as ros:
        # 10 %: with the servo queue the controller loses nothing itself, and at 5 % a
        # 139-sample trial kept <= 1 lost sample about once in 16 runs (Poisson, mean 4.5).
        with _start(ros, params, 'realtime', [ENCODER], drop=0.1) as procs:
            procs[3].wait_for_output('relay ready', 30.0)
            client = NodeClient(ros, procs=procs)
            client.wait_for_nodes(['plant_simulator', 'controller', 'ilc_learner'])
            records = client.collect_records()
            client.spin_for(1.0)  # let the loop settle after the start-up
            # Three trials in a row with > 1 % lost samples: run_ilc fails with the reason.
            ok, reply = client.trigger('ilc_learner/run_ilc', timeout=60.0)
            assert client.spin_until(lambda: len(records) >= 3, 5.0)
            assert all(p.running() for p in procs), client.logs()
            relay_log = procs[3].stdout
    counts = relay_counts(relay_log)[-1][1]
    assert not ok, reply
    assert '3 consecutive trials' in reply['error'] and 'bad samples' in reply['error'], reply
    assert len(records) == 3, [r.meta for r in records]
    for record in records:
        meta = record.meta
        assert not meta['aborted'], meta
        assert meta['feedforward'] == 'linear', meta  # nothing learned: f0 again
        assert meta['lost'] > 0.01 * meta['samples'], meta
        assert record.signals.shape[1] == meta['samples']
    assert counts['encoder_raw'][1] > 0, counts
    print(f'lost per trial {[r.meta["lost"] for r in records]} of '
          f'{records[0].meta["samples"]}; relay (forwarded, dropped) {counts}')


@pytest.mark.timeout(90)
def test_realtime_lost_commands_are_counted_late_and_the_loop_keeps_its_rate(tmp_path):
    params = write_config(tmp_path / 'params.yaml', _realtime_config())
    with ros_context() as ros:
        with _start(ros, params, 'realtime', [COMMAND], learner=False) as procs:
            procs[2].wait_for_output('relay ready', 30.0)
            # Commands flow through the relay before the trial: under load its match with
            # the controller's publisher came late, and then nothing had been dropped yet.
            procs[2].wait_for_output(r'current_command_raw=[1-9]\d*/', 30.0)
            client = NodeClient(ros, procs=procs)
            client.wait_for_nodes(['plant_simulator', 'controller'])
            diagnostics = client.collect(DiagnosticArray, '/diagnostics')
            records = client.collect_records()
            client.spin_for(1.0)
            record = client.run_trial(records, timeout=20.0)
            client.spin_for(1.5)
            assert all(p.running() for p in procs), client.logs()
            relay_log = procs[2].stdout
    # Every sample whose command was dropped is late: the plant held the previous one.
    plant = _statuses(diagnostics, 'plant_simulator')
    assert len(plant) >= 6, plant
    stamp, last = plant[-1]
    counts = relay_counts(relay_log)
    dropped = max(c['current_command_raw'][1] for t, c in counts if t < stamp - 0.05)
    assert dropped > 0, counts
    assert int(last['late_samples']) >= dropped, (last, dropped)
    assert int(last['missed_samples']) >= int(last['late_samples'])
    assert float(last['miss_fraction']) > 0.005, last  # beyond 0.5 %: ...
    assert last['level'] in ('WARN', 'ERROR'), last    # ... reported
    rates = sorted(float(values['rate_hz']) for _, values in plant[1:])
    assert abs(rates[len(rates) // 2] - 1000.0) <= 100.0, rates
    assert record.signals.shape[1] == record.meta['samples'] or record.meta['aborted']
    print(f'plant late {last["late_samples"]} missed {last["missed_samples"]} of '
          f'{last["sample"]} (commands dropped by then: {dropped}); rates {rates}; '
          f'trial lost {record.meta["lost"]}, aborted {record.meta["aborted"]}')
