"""
The refined simulated inverse through the nodes: computed off the servo thread.

Plant and controller run as separate processes on a stage with a 2 kHz current
loop, a 500 Hz mode (200 Hz in realtime at 1 kHz) and 3 % friction. The controller
is given the simulated inverse of that plant with ``feedforward.current_lag`` and
``feedforward.refine_iterations``: ``start_trial`` must answer at once with
``preparing: true``, refuse a second trial meanwhile, and the record must carry the
feedforward the core computes
(:func:`~wirebonder_ff.core.feedforward.compute_feedforward` with the loop's gains)
and ``meta['refined']``; in realtime the loop must keep running while it is computed.
"""

import math

from node_client import config_dict, node_set, write_config
import numpy as np
import pytest
from ros_harness import ros_context
from wirebonder_ff.core.config import config_from_dict, feedforward_from, gains_from
from wirebonder_ff.core.feedback import design_pid
from wirebonder_ff.core.feedforward import compute_feedforward

pytestmark = [pytest.mark.ros, pytest.mark.slow]

KF, MASS = 15.0, 0.9
TAU = 1.0 / (2.0 * math.pi * 2000.0)
ZETA = 0.02


def _stage(mode_hz):
    """Return the plant and the controller's feedforward of a stage with that mode."""
    w = 2.0 * math.pi * mode_hz
    c1, c2 = TAU + 2.0 * ZETA / w, 1.0 / w ** 2 + TAU * 2.0 * ZETA / w
    plant = {'friction.coulomb': 2.15, 'current_loop.bandwidth_hz': 2000.0,
             'flex_frequency_hz': mode_hz, 'flex_damping': ZETA}
    feedforward = {
        'feedforward.mode': 'wiener', 'feedforward.inverse': 'simulated',
        'feedforward.bases': ['velocity', 'acceleration', 'coulomb', 'jerk', 'snap'],
        'feedforward.theta': [3.0 / KF, MASS / KF, 2.15 / KF, MASS / KF * c1,
                              MASS / KF * c2],
        'feedforward.phi': 10.0, 'feedforward.coulomb_velocity': 1e-3,
        'feedforward.current_lag': TAU, 'feedforward.refine_iterations': 8}
    return plant, feedforward


def _check_record(rec, data, sample_time):
    assert not rec.meta.get('aborted'), rec.meta
    refined = rec.meta['refined']
    assert refined['iterations'] >= 1 and refined['model_rms'] > 0.0, refined
    config = config_from_dict(data)
    controller = config['controller']
    f, _ = compute_feedforward(feedforward_from(controller), rec.r, sample_time,
                               controller['servo.delay_samples'], gains_from(controller),
                               controller['u_max'])
    assert np.allclose(rec.f, f, rtol=0.0, atol=1e-9 * np.max(np.abs(f)))


@pytest.mark.timeout(120)
def test_a_refined_feedforward_is_prepared_then_run_in_lockstep(tmp_path):
    plant, feedforward = _stage(500.0)
    data = config_dict(plant=plant, controller=feedforward)
    params = write_config(tmp_path / 'params.yaml', data)
    with ros_context() as ros:
        with node_set(ros, params, ('plant_simulator', 'controller')) as (client, _):
            records = client.collect_records()
            ok, reply = client.trigger('controller/start_trial')
            assert ok and reply['preparing'] is True, reply
            ok, second = client.trigger('controller/start_trial')
            assert not ok and ('being prepared' in second['error']
                               or 'is running' in second['error']), second
            assert client.spin_until(
                lambda: any(r.meta.get('trial_id') == reply['trial_id'] for r in records),
                60.0), client.logs()
            rec = next(r for r in records if r.meta.get('trial_id') == reply['trial_id'])
            _check_record(rec, data, 5e-4)
            # Without the refinement the trial starts at once and tracks worse.
            client.set_ok('controller', {'feedforward.refine_iterations': 0})
            ok, plain = client.trigger('controller/start_trial')
            assert ok and plain['preparing'] is False, plain
            assert client.spin_until(
                lambda: any(r.meta.get('trial_id') == plain['trial_id'] for r in records),
                60.0), client.logs()
            first = next(r for r in records if r.meta.get('trial_id') == plain['trial_id'])
            assert 'refined' not in first.meta
            assert rec.rms_error < 0.5 * first.rms_error, (rec.rms_error, first.rms_error)


@pytest.mark.timeout(120)
def test_the_loop_keeps_running_while_a_refined_feedforward_is_prepared_in_realtime(tmp_path):
    common = {'mode': 'realtime', 'servo_rate_hz': 1000.0, 'diagnostics_period': 1.0}
    gains = design_pid(MASS, KF, 30.0)  # 1 kHz: as test_nodes_realtime.py
    plant, feedforward = _stage(200.0)  # below the Nyquist frequency of 1 kHz
    controller = dict(common, **feedforward, **{
        'feedback.kp': gains.kp, 'feedback.ki': gains.ki, 'feedback.kd': gains.kd,
        'feedback.tau': gains.tau, 'error_limit': 0.01})
    data = config_dict(plant=dict(common, **plant), controller=controller)
    params = write_config(tmp_path / 'params.yaml', data)
    with ros_context() as ros:
        with node_set(ros, params, ('plant_simulator', 'controller')) as (client, procs):
            records = client.collect_records()
            client.spin_for(1.0)
            rec = client.run_trial(records, timeout=60.0)
            assert all(p.running() for p in procs), client.logs()
    _check_record(rec, data, 1e-3)
