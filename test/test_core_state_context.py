"""
A learned state loaded under other conditions: what differs is said, what holds is kept.

A learner learns NOILC and the fit on the offline core's short task; its state goes
through the persistence format into a second learner, which is checked against the
same conditions (everything kept) and against another task, servo rate, nominal model
and feedback (:mod:`wirebonder_ff.core.state_context` decides per item).
"""

from dataclasses import replace

from fixtures import small_config
import numpy as np
import pytest
from wirebonder_ff.core.learning import FeedforwardLearner
from wirebonder_ff.core.persistence import load_state, save_state
from wirebonder_ff.core.simulated_backend import SimulationBackend
from wirebonder_ff.core.state_context import check_learned_state, differences

SHORT_TASK = {'task.distances': [0.01], 'task.accelerations': [50.0], 'task.dwell': 0.01,
              'task.lead': 0.01, 'task.settle': 0.02}


@pytest.fixture(scope='module')
def learned(tmp_path_factory):
    config = small_config(controller=SHORT_TASK)
    backend = SimulationBackend(config)
    learner = FeedforwardLearner.from_parameters(config['ilc_learner'])
    learner.run_ilc(backend, 2)
    learner.fit(backend.sample_time, backend.gains)
    path = tmp_path_factory.mktemp('state') / 'learner_state.npz'
    save_state(path, *learner.state())
    return config, backend, learner, path


def _loaded(config, path, **learner_values):
    learner = FeedforwardLearner.from_parameters(dict(config['ilc_learner'], **learner_values))
    learner.restore(*load_state(path))
    return learner


def test_the_header_records_rate_model_feedback_and_task(learned):
    config, backend, learner, path = learned
    _, header = load_state(path)
    under = header['learned_under']
    assert under['servo_rate_hz'] == pytest.approx(1.0 / backend.sample_time)
    assert under['feedback']['kp'] == backend.gains.kp
    assert under['model']['mass'] == config['ilc_learner']['model.mass']
    assert under['task'] == learner.task_id is not None


def test_the_same_conditions_keep_everything(learned):
    config, backend, learner, path = learned
    loaded = _loaded(config, path)
    assert check_learned_state(loaded) == []  # the own model, at load
    assert check_learned_state(loaded, backend.sample_time, backend.gains,
                               learner.task_id) == []
    np.testing.assert_array_equal(loaded.feedforward, learner.feedforward)
    np.testing.assert_array_equal(loaded.wiener.theta, learner.wiener.theta)
    # the error of the f_NOILC trial (the measured side of the output-error fits) too
    assert learner.feedforward_error is not None and np.any(learner.feedforward_error)
    np.testing.assert_array_equal(loaded.feedforward_error, learner.feedforward_error)


@pytest.mark.parametrize('change', ['task', 'model', 'feedback', 'drive delay', 'current loop',
                                    'loop_delay'])
def test_a_task_model_or_feedback_change_drops_noilc_and_keeps_the_fit(learned, change):
    config, backend, learner, path = learned
    extra, sample_time, gains, task = {}, backend.sample_time, backend.gains, learner.task_id
    delay = backend.delay_samples
    if change == 'task':
        task = 'another-task'
    elif change == 'model':
        extra = {'model.mass': 1.3 * config['ilc_learner']['model.mass']}
    elif change == 'drive delay':
        extra = {'model.delay_samples': 1}
    elif change == 'current loop':
        extra = {'model.current_loop_hz': 2000.0}
    elif change == 'loop_delay':
        delay += 1
    else:
        gains = replace(gains, kp=2.0 * gains.kp)
    change = 'model' if change in ('drive delay', 'current loop') else change
    loaded = _loaded(config, path, **extra)
    lines = check_learned_state(loaded, sample_time, gains, task, delay)
    assert lines[0].startswith(f'learned under {change} '), lines
    assert 'noilc: dropped' in lines[1] and change in lines[1], lines
    assert lines[2].startswith('fit: kept'), lines
    assert loaded.feedforward is None and loaded.reference is None and not loaded.noilc_rms
    assert loaded.feedforward_error is None
    np.testing.assert_array_equal(loaded.wiener.theta, learner.wiener.theta)
    assert loaded.linear is not None
    # Checked once: the kept state now counts as learned under these conditions.
    assert check_learned_state(loaded, sample_time, gains, task, delay) == []


def test_a_servo_rate_change_drops_everything(learned):
    config, backend, learner, path = learned
    loaded = _loaded(config, path)
    lines = check_learned_state(loaded, backend.sample_time / 2, backend.gains,
                                learner.task_id)
    assert 'learned under servo_rate_hz' in lines[0], lines
    assert [line.split(':')[0] for line in lines[1:]] == ['noilc', 'fit'], lines
    assert all('dropped' in line for line in lines[1:]), lines
    assert loaded.feedforward is None and loaded.wiener is None and loaded.linear is None


def test_a_state_without_conditions_is_kept_with_a_warning(learned):
    config, backend, learner, path = learned
    arrays, header = load_state(path)
    header.pop('learned_under')
    loaded = FeedforwardLearner.from_parameters(config['ilc_learner'])
    loaded.restore(arrays, header)
    lines = check_learned_state(loaded, backend.sample_time, backend.gains, 'x')
    assert len(lines) == 1 and 'kept unchecked' in lines[0]
    assert loaded.feedforward is not None and loaded.wiener is not None


def test_a_state_from_before_the_drive_delay_and_current_loop_fields_is_kept(learned):
    config, backend, learner, path = learned
    arrays, header = load_state(path)
    for key in ('delay_samples', 'current_loop_hz'):
        header['learned_under']['model'].pop(key)
    header['learned_under'].pop('loop_delay')
    loaded = FeedforwardLearner.from_parameters(config['ilc_learner'])
    loaded.restore(arrays, header)
    # Written before the fields existed: they were 0 then, as they are now; the loop
    # delay unknown to the state is not compared.
    assert check_learned_state(loaded, backend.sample_time, backend.gains, learner.task_id,
                               backend.delay_samples) == []
    assert loaded.feedforward is not None


def test_differences_ignore_round_off_and_unknown_conditions():
    stored = {'servo_rate_hz': 2000.0, 'model': {'mass': 0.9}, 'task': 'a'}
    assert differences(stored, {'servo_rate_hz': 2000.0 * (1 + 1e-12),
                                'model': {'mass': 0.9}}) == {}
    assert differences(stored, {'servo_rate_hz': 1000.0}) == {
        'servo_rate_hz': (2000.0, 1000.0)}
