"""
The safe abort: what a trial beyond ``error_limit`` leaves behind (core closed loop).

The core's closed loop runs the same per-sample code as the controller node in lockstep
(:class:`~wirebonder_ff.core.servo.ServoController`; the node-set trials equal the
core's, see test_nodes_lockstep.py). A feedforward pulse of u_max for 30 ms throws the
stage off its reference: the trial aborts, its command stays within u_max and ramps to
zero, and the controller then regulates where the stage is. In lockstep nothing runs
between trials, so the next trial finds the stage millimetres off its start: it first
brings it back (homing: an unrecorded, feedback-only move with a settle), then runs as
a normal trial. The same through the nodes (separate processes, lockstep).
"""

from node_client import config_dict, node_set, write_config
import numpy as np
import pytest
from ros_harness import ros_context
from wirebonder_ff.core.config import config_from_dict
from wirebonder_ff.core.feedforward import FeedforwardSpec
from wirebonder_ff.core.simulated_backend import SimulationBackend


def _aborted_backend():
    """Return a backend after one normal trial and one aborted by a u_max pulse, and it."""
    config = config_from_dict(config_dict())
    backend = SimulationBackend(config)
    backend.run(FeedforwardSpec('none'))
    n = backend.reference.size
    u_max = config['controller']['u_max']
    pulse = np.where(np.arange(n) < 60, u_max, 0.0)
    aborted = backend.run(FeedforwardSpec('ilc', signal=tuple(pulse)))
    return config, backend, aborted


def test_an_aborted_trial_limits_and_ramps_its_command():
    config, backend, aborted = _aborted_backend()
    c = config['controller']
    assert aborted.meta['aborted'] and 'error_limit' in aborted.meta['abort_reason']
    k = aborted.meta['samples_run']
    assert abs(aborted.e[k - 1]) > c['error_limit']
    assert np.max(np.abs(aborted.u)) <= c['u_max']
    # After the record ends, the command ramps linearly to zero (40 samples).
    controller = backend.loop.controller
    assert not controller.active and controller.last_command == 0.0


def _normal_trial_error(config):
    """Return max|e| of a second feedback-only trial from rest (no abort before it)."""
    backend = SimulationBackend(config)
    backend.run(FeedforwardSpec('none'))
    return float(np.max(np.abs(backend.run(FeedforwardSpec('none')).e)))


def test_after_an_abort_the_next_trials_do_not_throw_the_stage_away():
    config, backend, aborted = _aborted_backend()
    threshold = config['controller']['homing.threshold']
    # The abort left the stage millimetres off the start, still moving.
    assert abs(backend.loop.plant.position) > 1e-3
    normal = _normal_trial_error(config)
    records = [backend.run(FeedforwardSpec('none')) for _ in range(3)]
    first = records[0]
    assert first.meta['homing_samples'] > 0 and abs(first.meta['homed_from']) > 1e-3
    for rec in records:
        assert not rec.meta['aborted'], rec.meta
        assert abs(rec.y[0]) <= threshold, rec.y[0]   # back at the start when recorded
        assert rec.signals.shape[1] == rec.meta['samples']
        # A normal trial: the error of a feedback-only trial from rest, within 1 %.
        assert np.max(np.abs(rec.e)) == pytest.approx(normal, rel=0.01)
    assert all(r.meta['homing_samples'] == 0 for r in records[1:])  # only when needed


def test_a_trial_begun_after_coasting_homes_from_where_the_stage_went():
    # A servo topic fault aborts a trial mid-move: the controller coasts (its readings
    # not fed back) while the command ramps to zero and the stage runs on. The next
    # trial decides on homing from the last reading coasted through, not from the
    # reading before the fault.
    config = config_from_dict(config_dict())
    backend = SimulationBackend(config)
    backend.run(FeedforwardSpec('none'))
    ctrl = backend.loop.controller
    plant = backend.loop.plant
    r = backend.reference
    ctrl.begin_trial(r, np.zeros_like(r))
    while ctrl.sample_in_trial < 140:  # into the move
        plant.advance(ctrl.step(plant.measurement))
    before_fault = ctrl.last_measurement
    ctrl.abort('servo topic fault')
    while ctrl.active:
        y = plant.measurement
        plant.advance(ctrl.coast(y))
    assert abs(y - before_fault) > config['controller']['homing.threshold']
    ctrl.take_record()
    ctrl.begin_trial(r, np.zeros_like(r))
    while ctrl.active:
        plant.advance(ctrl.step(plant.measurement))
    rec = ctrl.take_record()
    assert rec.meta['homed_from'] == y, rec.meta
    assert not rec.meta['aborted'], rec.meta
    assert abs(rec.y[0] - r[0]) <= config['controller']['homing.threshold']


def test_late_commands_are_counted_only_for_recorded_samples():
    # The realtime controller counts a sample late when its command went out more than
    # a period after the plant published it, for the samples it records (``recording``
    # before the step, as the node checks it); homing samples are not recorded.
    config, backend, _ = _aborted_backend()
    ctrl = backend.loop.controller
    plant = backend.loop.plant
    r = backend.reference
    ctrl.begin_trial(r, np.zeros_like(r))
    homing = 0
    while ctrl.homing_active:
        assert not ctrl.recording and ctrl.active
        plant.advance(ctrl.step(plant.measurement))
        homing += 1
    assert homing > 0
    for k in range(5):
        assert ctrl.recording
        plant.advance(ctrl.step(plant.measurement))
        ctrl.count_late()
    while ctrl.active:
        plant.advance(ctrl.step(plant.measurement))
    rec = ctrl.take_record()
    assert rec.meta['late'] == 5 and not rec.meta['aborted']


def test_homing_that_cannot_follow_aborts_safely():
    # A homing acceleration far beyond u_max's reach cannot be tracked: the homing
    # move itself aborts at the error limit (an empty record, command ramped to zero).
    # A 1 mm limit: the stage is thrown farther (12.8 mm at the default loop delay d = 1),
    # so the shortest homing move (10 samples) cannot be followed within the limit; with
    # the 2 mm default and d = 1 the aborted stage comes to 2.9 mm, moving back, and the
    # homing error peaks at 1.7 mm.
    data = config_dict(controller={'homing.acceleration': 5e3, 'homing.settle': 0.0,
                                   'error_limit': 1e-3})
    config = config_from_dict(data)
    backend = SimulationBackend(config)
    n = backend.reference.size
    u_max = config['controller']['u_max']
    backend.run(FeedforwardSpec('ilc', signal=tuple(np.where(np.arange(n) < 200, u_max,
                                                             0.0))))
    rec = backend.run(FeedforwardSpec('none'))
    error_limit = config['controller']['error_limit']
    assert abs(rec.meta['homed_from'] - backend.reference[0]) > 5.0 * error_limit, rec.meta
    assert rec.meta['aborted'] and 'homing' in rec.meta['abort_reason'], rec.meta
    assert rec.signals.shape[1] == 0
    assert backend.loop.controller.last_command == 0.0  # the abort ramp ended at zero


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(120)
def test_through_the_nodes_the_trial_after_an_abort_homes_first(tmp_path):
    data = config_dict()
    config = config_from_dict(data)
    n = SimulationBackend(config).reference.size
    u_max = config['controller']['u_max']
    pulse = [u_max if k < 60 else 0.0 for k in range(n)]
    params = write_config(tmp_path / 'params.yaml', data)
    with ros_context() as ros:
        with node_set(ros, params, ('plant_simulator', 'controller')) as (client, procs):
            records = client.collect_records()
            client.run_trial(records)
            client.set_ok('controller', {'feedforward.signal': pulse,
                                         'feedforward.mode': 'ilc'})
            aborted = client.run_trial(records)
            client.set_ok('controller', {'feedforward.mode': 'none'})
            after = [client.run_trial(records) for _ in range(2)]
            assert all(p.running() for p in procs), client.logs()
    assert aborted.meta['aborted']
    first = after[0]
    assert first.meta['homing_samples'] > 0, first.meta
    for rec in after:
        assert not rec.meta['aborted'], rec.meta
        assert abs(rec.y[0]) <= config['controller']['homing.threshold']
    assert np.max(np.abs(after[-1].e)) == pytest.approx(_normal_trial_error(config), rel=0.01)
