"""
Bad encoder samples: the controller never sends a wild command and keeps running.

The controller runs alone (its own process, lockstep and realtime); the test plays the
plant: a :class:`~wirebonder_ff.core.plant.HammersteinPlant` in the test process answers
every ``current_command`` with the next ``encoder`` sample (sensor_msgs/JointState), and
at chosen samples sends instead, or as well, a bad message: position ``[nan]``,
``[inf]`` or empty (rejected: the controller holds its last command and marks the sample
in the record's ``meta['rejected']``), a stamp going backwards with a wild position
(counted out of order, never used), and a duplicate stamp with a wild position (answered
again with the command already sent). In lockstep a second trial gets a finite but absurd
reading: the command is clipped to ``u_max`` and the trial aborts safely. Every command
must be finite and within ``u_max``; ``/diagnostics`` reports the counts with level WARN
(or ERROR once a trial was aborted).

Two former bugs have their tests here: a restarted plant (stamps from 0 again) is
served, and a trial that stalls before its first sample is published as an aborted,
empty record that decodes.
"""

import math
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from node_client import config_dict, node_set, write_config
import pytest
from ros_harness import ros_context, spin_until
from sensor_msgs.msg import JointState
from wirebonder_ff.core.config import config_from_dict
from wirebonder_ff.core.feedback import design_pid
from wirebonder_ff.core.plant import HammersteinPlant
from wirebonder_ff.nodes.messages import ns_to_stamp, servo_qos, stamp_to_ns

pytestmark = [pytest.mark.ros, pytest.mark.slow]

WILD = 0.5  # m: a position 50 x the move distance, finite
REJECTED = ('nan', 'inf', 'empty')
FAULTS = ('nan', 'backwards', 'inf', 'duplicate', 'empty', 'backwards', 'duplicate')


class TestPlant:
    """
    The plant, played by the test: one encoder sample per command, with injected faults.

    Parameters
    ----------
    node : rclpy.node.Node
        The test's node (publisher on ``encoder``, subscription on ``current_command``).
    config : wirebonder_ff.core.config.Config
        The configuration (the simulated plant and the servo rate).
    mode : str
        ``lockstep`` or ``realtime`` (QoS; in realtime a sample whose command does not
        come within ``hold`` seconds is followed by the next one, the command held).

    """

    __test__ = False  # not a test class
    hold = 0.05  # s
    gap = 0.004  # s between a sample and an extra message (realtime: depth-1 queues)

    def __init__(self, node, config, mode):
        self.plant = HammersteinPlant(config.plant)
        self.period_ns = int(round(1e9 * config.plant.sample_time))
        self.mode = mode
        self.node = node
        qos = servo_qos(mode)
        self.pub = node.create_publisher(JointState, 'encoder', qos)
        self.sub = node.create_subscription(JointState, 'current_command', self._on_command,
                                            qos)
        self.faults = {}       # plant sample index -> fault kind
        self.injected = []     # (sample index, kind) of the faults sent
        self.commands = []     # (stamp [ns], u [A]) of every command received
        self.positions = {}    # sample index -> position list sent as that sample
        self._queue = []       # (due monotonic time, stamp index, position list)
        self._answered = False
        self._last_u = 0.0
        self._sent_at = None
        self._duplicate = None

    def close(self):
        """Stop playing the plant (destroy the publisher and the subscription)."""
        self._queue = []
        self.node.destroy_publisher(self.pub)
        self.node.destroy_subscription(self.sub)

    def connected(self):
        """Tell whether the controller's subscription and publisher are matched."""
        return self.pub.get_subscription_count() >= 1 and self.sub.get_publisher_count() >= 1

    def _send(self, k, position):
        msg = JointState()
        msg.name = ['x']
        ns_to_stamp(msg.header.stamp, k * self.period_ns)
        msg.position = list(position)
        self.pub.publish(msg)

    def send_sample(self, delay=0.0):
        """Queue the current sample (after ``delay`` [s]) and its fault, if any."""
        k = self.plant.sample
        now = time.monotonic() + delay
        fault = self.faults.pop(k, None)
        position = {'nan': [math.nan], 'inf': [math.inf], 'empty': [],
                    'wild': [WILD]}.get(fault, [self.plant.measurement])
        self.positions[k] = position
        if fault is not None:
            self.injected.append((k, fault))
        if fault == 'backwards' and k >= 3:  # an older stamp first, with a wild value
            self._queue += [(now, k - 3, [WILD]), (now + self.gap, k, position)]
        else:
            self._queue.append((now, k, position))
        if fault == 'duplicate':  # sent again once answered (see _advance)
            self._duplicate = k
        self._answered = False

    def poll(self):
        """Send what is due; in realtime, move on when a command did not come in time."""
        now = time.monotonic()
        while self._queue and self._queue[0][0] <= now:
            _, k, position = self._queue.pop(0)
            self._send(k, position)
            if k == self.plant.sample:
                self._sent_at = now
        if self.mode == 'realtime' and not self._queue and not self._answered and \
                self._sent_at is not None and now - self._sent_at > self.hold:
            self._advance(self._last_u)  # zero-order hold, as the realtime plant does

    def _advance(self, u):
        k = self.plant.sample
        self.plant.advance(u)
        if self._duplicate == k:  # the same stamp again, with a wild value
            self._queue.append((time.monotonic(), k, [WILD]))
            self._duplicate = None
            self.send_sample(self.gap)
        else:
            self.send_sample()

    def _on_command(self, msg):
        t_ns = stamp_to_ns(msg.header.stamp)
        u = msg.effort[0] if len(msg.effort) else math.nan
        self.commands.append((t_ns, u))
        if self._answered or t_ns != self.plant.sample * self.period_ns:
            return  # an answer to a duplicate or an older sample
        self._answered = True
        self._last_u = u
        self._advance(u)


def collect_records(client):
    """
    Collect trial records like ``NodeClient.collect_records``, keeping refused ones apart.

    Returns
    -------
    tuple
        ``(records, refused)``: decoded TrialRecords, and the ValueError messages of
        records that :func:`record_from_message` refused.

    """
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray
    from wirebonder_ff.nodes.messages import record_from_message
    records, refused = [], []

    def decode(msg):
        try:
            records.append(record_from_message(msg))
        except ValueError as err:
            refused.append(str(err))

    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
    client.node.create_subscription(Float64MultiArray, 'trial/record', decode, qos)
    return records, refused


def _controller_statuses(messages):
    return [(status.level, {kv.key: kv.value for kv in status.values})
            for msg in messages for status in msg.status
            if status.name.startswith('controller')]


def _config(mode):
    if mode == 'lockstep':
        return config_dict(controller={'diagnostics_period': 0.2})
    gains = design_pid(0.9, 15.0, 30.0)  # the default gains are for 2 kHz
    common = {'mode': 'realtime', 'servo_rate_hz': 1000.0}
    return config_dict(plant=common, controller=dict(
        common, **{'feedback.kp': gains.kp, 'feedback.ki': gains.ki,
                   'feedback.kd': gains.kd, 'feedback.tau': gains.tau,
                   'error_limit': 0.01, 'diagnostics_period': 0.2}))


def _run_trial(client, plant, records, faults, timeout=60.0):
    """Start a trial, inject ``faults`` (offsets from its first sample), wait for it."""
    guess = plant.plant.sample  # lockstep: the waiting sample is the trial's first
    future = client.trigger_async('controller/start_trial')
    assert spin_until(client.ros, future.done, 20.0, 0.01, plant.poll), client.logs()
    assert future.result().success, future.result().message
    if plant.mode == 'realtime':
        guess = plant.plant.sample + 2
    plant.faults.update({guess + offset: kind for offset, kind in faults.items()})
    count = len(records)
    assert spin_until(client.ros, lambda: len(records) > count, timeout, 0.02, plant.poll), \
        f'no trial record\n{client.logs()}'
    record = records[-1]
    # The plant sample of the trial's first sample: where the record's first readings
    # (before any fault) are the positions sent.
    starts = [s for s in range(guess - 8, guess + 1)
              if all(plant.positions.get(s + j, [None]) == [record.y[j]] for j in range(12))]
    assert len(starts) == 1, (guess, starts)
    return record, starts[0]


@pytest.mark.timeout(90)
@pytest.mark.parametrize('mode', ['lockstep', 'realtime'])
def test_bad_encoder_samples_give_bounded_commands_and_are_reported(tmp_path, mode):
    data = _config(mode)
    config = config_from_dict(data)
    u_max = config['controller']['u_max']
    params = write_config(tmp_path / 'params.yaml', data)
    with ros_context() as ros:
        with node_set(ros, params, ('controller',)) as (client, procs):
            plant = TestPlant(client.node, config, mode)
            records = client.collect_records()
            diagnostics = client.collect(DiagnosticArray, '/diagnostics')
            assert client.spin_until(plant.connected, 20.0), client.logs()
            plant.send_sample()
            plant.poll()
            # Faults from sample 20 of the trial on, 15 samples apart.
            faults = {20 + 15 * i: kind for i, kind in enumerate(FAULTS)}
            record, start = _run_trial(client, plant, records, faults)
            trial_faults = [(k - start, kind) for k, kind in plant.injected]
            if mode == 'lockstep':
                # A finite but absurd reading: clipped command, safe abort.
                wild, _ = _run_trial(client, plant, records, {30: 'wild'})
            aborted = 1 if mode == 'lockstep' else 0
            assert client.spin_until(lambda: any(
                int(values.get('rejected_samples', 0)) >= 3 and
                int(values.get('out_of_order_samples', 0)) >= 1 and
                int(values.get('aborted_trials', 0)) >= aborted
                for _, values in _controller_statuses(diagnostics)), 10.0), \
                f'{_controller_statuses(diagnostics)[-1:]}\n{client.logs()}'
            assert procs[0].running(), client.logs()
            # Still serving: the next start_trial is accepted.
            ok, reply = client.trigger('controller/start_trial')
            assert ok, reply

    assert len(plant.commands) > record.meta['samples']
    bad = [(t, u) for t, u in plant.commands if not (math.isfinite(u) and abs(u) <= u_max)]
    assert not bad, f'commands beyond u_max or not finite: {bad[:5]}'
    # The trial ran to its end; every rejected sample is marked and held.
    assert not record.meta['aborted'], record.meta
    assert record.signals.shape[1] == record.meta['samples']
    rejected_at = [k for k, kind in trial_faults if kind in REJECTED and k > 0]
    assert len(rejected_at) == len(REJECTED), (trial_faults, plant.injected)
    assert record.meta['rejected'] == len(REJECTED), record.meta
    for k in rejected_at:
        assert record.u[k] == record.u[k - 1], (k, record.u[k - 2:k + 2])
        assert record.y[k] == record.y[k - 1], (k, record.y[k - 2:k + 2])
    assert max(abs(record.y)) < 0.1 * WILD  # no wild value reached the record
    assert record.meta['lost'] == 0, record.meta
    level, values = _controller_statuses(diagnostics)[-1]
    assert level in (DiagnosticStatus.WARN, DiagnosticStatus.ERROR), (level, values)
    assert int(values['rejected_samples']) >= len(REJECTED), values
    assert int(values['out_of_order_samples']) >= 1, values
    if mode == 'lockstep':
        # Exactly the two backwards stamps are out of order (duplicates are answered).
        assert int(values['out_of_order_samples']) == FAULTS.count('backwards'), values
        assert wild.meta['aborted'], wild.meta
        assert 'error_limit' in wild.meta['abort_reason']
        assert wild.meta['samples_run'] == 31, wild.meta
        assert abs(wild.u[30]) == u_max  # clipped, not wild
        assert level == DiagnosticStatus.ERROR and int(values['aborted_trials']) == 1
    print(mode, 'commands', len(plant.commands), 'faults', trial_faults,
          {k: values[k] for k in ('rejected_samples', 'out_of_order_samples')})


@pytest.mark.timeout(60)
def test_the_controller_serves_a_restarted_plant(tmp_path):
    # The test process plays the plant: the default 5 s stall watchdog, so a loaded
    # machine pausing this process does not abort the trial (with 1 s the second trial
    # came back aborted once under load, most likely stalled).
    data = config_dict()
    config = config_from_dict(data)
    params = write_config(tmp_path / 'params.yaml', data)
    with ros_context() as ros:
        with node_set(ros, params, ('controller',)) as (client, (controller,)):
            records, refused = collect_records(client)
            for run in range(2):  # the second plant starts from sample 0 again
                plant = TestPlant(client.node, config, 'lockstep')
                assert client.spin_until(plant.connected, 20.0), client.logs()
                plant.send_sample()
                plant.poll()
                if run == 1:
                    # This plant has no heartbeat: start the trial once the controller
                    # has seen its first sample (else start_trial can overtake it, and
                    # the trial answers the old plant's last sample instead).
                    def followed():
                        return 'plant restarted, following it' in controller.log

                    for _ in range(10):  # resent: it may go out before DDS matched
                        if client.spin_until(followed, 1.0):
                            break
                        plant.send_sample()
                        plant.poll()
                    assert followed(), client.logs()
                ok, reply = client.trigger('controller/start_trial')
                assert ok, reply
                assert spin_until(client.ros, lambda: len(records) + len(refused) > run,
                                  20.0, 0.02, plant.poll), client.logs()
                plant.close()
    assert not refused, refused
    first, second = records
    assert not first.meta['aborted'], (first.meta.get('abort_reason'), first.meta)
    assert not second.meta['aborted'], (second.meta.get('abort_reason'), second.meta)


@pytest.mark.timeout(60)
def test_a_trial_stalled_before_its_first_sample_is_a_valid_aborted_record(tmp_path):
    data = config_dict(controller={'stall_timeout': 0.5})
    params = write_config(tmp_path / 'params.yaml', data)
    with ros_context() as ros:
        with node_set(ros, params, ('controller',)) as (client, _):
            records, refused = collect_records(client)
            ok, reply = client.trigger('controller/start_trial')  # no plant is running
            assert ok, reply
            assert client.spin_until(lambda: records or refused, 10.0), client.logs()
    assert not refused, refused
    assert records[0].meta['aborted'] and 'stalled' in records[0].meta['abort_reason']


@pytest.mark.timeout(60)
def test_a_trial_started_on_a_restarted_plant_aborts_at_once(tmp_path):
    # The race: the plant is restarted and start_trial overtakes its first sample, so
    # the trial answers the old plant's last sample; the new plant's stamps are older
    # than the trial's first. The trial must end at once as "plant restarted", not
    # after the stall timeout (set long here so the difference shows).
    stall = 30.0
    data = config_dict(controller={'stall_timeout': stall})
    config = config_from_dict(data)
    params = write_config(tmp_path / 'params.yaml', data)
    with ros_context() as ros:
        with node_set(ros, params, ('controller',)) as (client, _):
            records, refused = collect_records(client)
            plant = TestPlant(client.node, config, 'lockstep')
            assert client.spin_until(plant.connected, 20.0), client.logs()
            plant.send_sample()
            plant.poll()
            ok, reply = client.trigger('controller/start_trial')
            assert ok, reply
            # A whole task in lockstep, one round trip per sample: 60 s (4 s unloaded; once
            # over 20 s in a full suite run).
            assert spin_until(client.ros, lambda: records or refused, 60.0, 0.02,
                              plant.poll), client.logs()
            plant.close()
            plant = TestPlant(client.node, config, 'lockstep')  # from sample 0 again
            assert client.spin_until(plant.connected, 20.0), client.logs()
            ok, reply = client.trigger('controller/start_trial')  # before its first sample
            assert ok, reply
            started = time.monotonic()
            plant.send_sample()
            plant.poll()
            assert spin_until(client.ros, lambda: len(records) + len(refused) > 1, 10.0, 0.02,
                              plant.poll), client.logs()
            waited = time.monotonic() - started
            # The controller follows the new plant: the next trial runs on it.
            ok, reply = client.trigger('controller/start_trial')
            assert ok, reply
            assert spin_until(client.ros, lambda: len(records) + len(refused) > 2, 60.0, 0.02,
                              plant.poll), client.logs()
            plant.close()
    assert not refused, refused
    first, raced, third = records
    assert not first.meta['aborted'], first.meta
    assert raced.meta['aborted'], raced.meta
    assert raced.meta['abort_reason'].startswith('plant restarted'), raced.meta
    assert waited < 0.5 * stall, waited
    assert not third.meta['aborted'], (third.meta.get('abort_reason'), third.meta)
    assert third.meta['samples'] == first.meta['samples']
