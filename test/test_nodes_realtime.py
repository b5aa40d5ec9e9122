"""
Realtime mode: the plant's wall-clock loop at 1 kHz and its diagnostics.

Plant and controller run as separate processes with ``mode: realtime``; the test
listens on ``/diagnostics`` for a few seconds (and runs one trial meanwhile). Only the
loop rate is checked against a bound; deadline figures are reported, not asserted,
since the machine is shared.
"""

from diagnostic_msgs.msg import DiagnosticArray
from node_client import config_dict, node_set, write_config
import pytest
from ros_harness import ros_context
from wirebonder_ff.core.feedback import design_pid

pytestmark = [pytest.mark.ros, pytest.mark.slow]

RATE_HZ = 1000.0
PLANT_KEYS = ('rate_hz', 'late_samples', 'deadline_misses', 'miss_fraction',
              'jitter_us_p50', 'jitter_us_p99', 'jitter_us_max')


def _statuses(messages, prefix):
    """Return ``[(stamp [s], {key: value})]`` of the statuses whose name starts so."""
    out = []
    for msg in messages:
        stamp = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
        for status in msg.status:
            if status.name.startswith(prefix):
                out.append((stamp, {kv.key: kv.value for kv in status.values}))
    return out


@pytest.mark.timeout(90)
def test_realtime_loop_rate_and_diagnostics(tmp_path):
    common = {'mode': 'realtime', 'servo_rate_hz': RATE_HZ, 'diagnostics_period': 1.0}
    # Feedback for 1 kHz: 30 Hz bandwidth (the default gains are for 60 Hz at 2 kHz,
    # which leaves too little phase margin for the sample delays of a loaded machine).
    gains = design_pid(0.9, 15.0, 30.0)
    controller = dict(common, **{'feedback.kp': gains.kp, 'feedback.ki': gains.ki,
                                 'feedback.kd': gains.kd, 'feedback.tau': gains.tau,
                                 'error_limit': 0.01})  # no feedforward: mm of error
    data = config_dict(plant=common, controller=controller)
    params = write_config(tmp_path / 'params.yaml', data)
    with ros_context() as ros:
        with node_set(ros, params, ('plant_simulator', 'controller')) as (client, procs):
            diagnostics = client.collect(DiagnosticArray, '/diagnostics')
            records = client.collect_records()
            client.spin_for(1.5)
            record = client.run_trial(records, timeout=30.0)
            client.spin_for(2.5)
            assert all(p.running() for p in procs), client.logs()
    stamped = _statuses(diagnostics, 'plant_simulator')
    plant = [values for _, values in stamped]
    controller = [values for _, values in _statuses(diagnostics, 'controller')]
    assert len(plant) >= 3, f'{len(plant)} plant diagnostics in ~4 s'
    assert controller, 'no controller diagnostics'
    last = plant[-1]
    missing = [k for k in PLANT_KEYS if k not in last]
    assert not missing, f'plant diagnostics lack {missing}: {last}'
    assert last['mode'] == 'realtime'
    # The loop runs at the nominal rate within 10 %: the median of the windows after
    # the first, and the average over the whole run (samples per wall-clock second
    # between the first and the last message).
    rates = sorted(float(status['rate_hz']) for status in plant[1:])
    median = rates[len(rates) // 2]
    assert abs(median - RATE_HZ) <= 0.1 * RATE_HZ, rates
    (t0, first), (t1, _) = stamped[0], stamped[-1]
    average = (int(last['sample']) - int(first['sample'])) / (t1 - t0)
    assert abs(average - RATE_HZ) <= 0.1 * RATE_HZ, (average, plant)
    for key in ('late_samples', 'deadline_misses'):
        assert int(last[key]) >= 0
    assert 0.0 <= float(last['miss_fraction']) <= 1.0
    assert float(last['jitter_us_p50']) <= float(last['jitter_us_p99']) <= \
        float(last['jitter_us_max'])
    # Both servo processes report the scheduling they got: SCHED_FIFO at the default
    # priority, or the normal scheduler with the kernel's refusal spelled out.
    for values in (last, controller[-1]):
        assert values['scheduling'] == 'SCHED_FIFO 50' or \
            values['scheduling'].startswith('SCHED_OTHER (SCHED_FIFO 50 refused'), values
    # The controller reports its own loop; its trial came back whole.
    assert 'rate_hz' in controller[-1] and controller[-1]['mode'] == 'realtime'
    assert record.signals.shape[1] == record.meta['samples'] and not record.meta['aborted']
    assert 0 <= record.meta['late'] <= record.meta['samples'], record.meta
    print(f'plant: average {average:.1f} Hz, windows {rates},',
          {k: last[k] for k in PLANT_KEYS + ('sample',)},
          f'controller rate_hz {controller[-1]["rate_hz"]}, trial late samples',
          record.meta.get('late'))
