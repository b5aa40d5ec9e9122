"""
Feedforward models in the controller, the learner and its state file (no ROS processes).

The controller's f for any basis and nonlinearity is the core's model_feedforward;
the paper's default is wiener_feedforward bit for bit; parameters are refused one
field at a time and their lengths at the trial; the learner's models survive a
state-file round trip and an old file without them still loads.
"""

import numpy as np
import pytest
from wirebonder_ff.core.bases import feedforward_basis
from wirebonder_ff.core.config import gains_from, task_from
from wirebonder_ff.core.feedforward import compute_feedforward, FeedforwardSpec, preview
from wirebonder_ff.core.feedforward_models import model_feedforward
from wirebonder_ff.core.learning import FeedforwardLearner
from wirebonder_ff.core.model_specs import controller_parameters, model_spec
from wirebonder_ff.core.parameter_table import check_value, node_defaults
from wirebonder_ff.core.persistence import load_state, save_state
from wirebonder_ff.core.reference import task_reference
from wirebonder_ff.core.wiener import wiener_feedforward
from wirebonder_ff.nodes.controller import _check, trial_inputs

TS = 5e-4


def _values(**changes):
    values = node_defaults('controller')
    values.update({'task.distances': [0.01, 0.01], 'task.accelerations': [40.0, 80.0]})
    values.update(changes)
    return values


def test_default_feedforward_is_the_papers_bit_for_bit():
    values = _values(**{'feedforward.mode': 'wiener', 'feedforward.theta': [0.2, 0.06],
                        'feedforward.phi': 9.0})
    _, r, f, clipped = trial_inputs(values, TS)
    r = preview(r, values['servo.delay_samples'])  # F(theta) acts on r previewed by d
    expect, n_clip = wiener_feedforward([0.2, 0.06], 9.0, feedforward_basis(r, TS))
    assert np.array_equal(f, expect) and clipped == n_clip


@pytest.mark.parametrize('nonlinearity, extra', [
    ('atanh', {'feedforward.phi': 7.0}),
    ('algebraic', {'feedforward.phi': 7.0}),
    ('monotone', {'feedforward.knots': [1.5, 3.0, 4.5], 'feedforward.log_slopes':
                  [0.02, 0.1, 0.4]}),
])
def test_controller_f_of_a_model_is_model_feedforward(nonlinearity, extra):
    bases = ['velocity', 'acceleration', 'coulomb', 'jerk']
    theta = [0.2, 0.06, 0.15, 1e-5]
    values = _values(**{'feedforward.mode': 'wiener', 'feedforward.bases': bases,
                        'feedforward.theta': theta, 'feedforward.nonlinearity': nonlinearity,
                        'feedforward.coulomb_velocity': 2e-3, **extra})
    _, r, f, _ = trial_inputs(values, TS)
    r = preview(r, values['servo.delay_samples'])  # F(theta) acts on r previewed by d
    params = {'phi': extra['feedforward.phi']} if 'feedforward.phi' in extra else \
        {'knots': extra['feedforward.knots'], 'log_slopes': extra['feedforward.log_slopes']}
    expect, _ = model_feedforward(r, TS, bases, theta, nonlinearity, params, 2e-3)
    assert np.array_equal(f, expect)
    assert np.max(np.abs(f - feedforward_basis(r, TS, bases, 2e-3).T @ theta)) > 0.05
    # mode linear: the same bases without h.
    values['feedforward.mode'] = 'linear'
    _, _, f_lin, _ = trial_inputs(values, TS)
    assert np.array_equal(f_lin, model_feedforward(r, TS, bases, theta, 'identity',
                                                   coulomb_velocity=2e-3)[0])


@pytest.mark.parametrize('name, value, needle', [
    ('feedforward.bases', ['velocity', 'torque'], 'torque'),
    ('feedforward.bases', ['acceleration', 'acceleration'], 'repeats'),
    ('feedforward.bases', 'velocity', 'list of strings'),
    ('feedforward.nonlinearity', 'identity', 'atanh, algebraic, monotone'),
    ('feedforward.theta', [0.0] * 8, 'length'),  # more than BASES
    ('feedforward.knots', [0.0, 1.0], '[1e-09, 1e+09]'),
    ('ilc_learner:fit.candidates', ['paper', 'paper2=velocity:spline'], 'spline'),
])
def test_a_bad_field_is_refused_with_its_name(name, value, needle):
    node, _, name = name.rpartition(':')
    node = node or 'controller'
    with pytest.raises(ValueError, match=name) as err:
        check_value(node, name, value)
        if node == 'controller':  # what the table lets through, the field check refuses
            FeedforwardSpec(**{name.split('.')[1]: value})
    assert needle in str(err.value)


def test_field_checks_that_need_two_parameters_wait_for_the_trial():
    values = _values(**{'feedforward.bases': ['velocity', 'acceleration', 'snap']})
    _check(values)  # ros2 param set: one at a time, theta comes next
    with pytest.raises(ValueError, match='one theta per basis'):
        trial_inputs(values, TS)
    values = _values(**{'feedforward.knots': [2.0, 1.0]})
    with pytest.raises(ValueError, match='strictly increasing'):
        _check(values)
    values = _values(**{'feedforward.nonlinearity': 'monotone',
                        'feedforward.knots': [1.0, 2.0], 'feedforward.mode': 'wiener'})
    _check(values)
    with pytest.raises(ValueError, match='one per knot'):
        trial_inputs(values, TS)


@pytest.fixture(scope='module')
def learned():
    """Fit three models to a 'NOILC result' that is the paper model's f."""
    learner = FeedforwardLearner.from_parameters(
        {**node_defaults('ilc_learner'), 'fit.grid_points': 8,
         'fit.candidates': ['paper', 'linear', 'coulomb_monotone']}, 2000.0)
    r = task_reference(_task(), TS)
    learner.reference = r
    learner.feedforward, _ = wiener_feedforward([0.2, 0.06], 10.0, feedforward_basis(r, TS))
    learner.fit(TS, _gains())
    return learner


def _task():
    return task_from(_values())


def _gains():
    return gains_from(node_defaults('controller'))


def test_fit_chooses_the_generating_model_and_applies_the_papers_fit(learned):
    assert learned.models.best == 'paper'
    assert set(learned.models.fits) == {'paper', 'linear', 'coulomb_monotone'}
    spec = learned.chosen_feedforward()
    assert spec.theta == tuple(learned.wiener.theta) and spec.phi == learned.wiener.phi
    params = controller_parameters(spec)
    assert params['feedforward.bases'] == ['velocity', 'acceleration']
    assert params['feedforward.nonlinearity'] == 'atanh'
    mono = learned.model_fit('coulomb_monotone')
    f_ctrl, _ = compute_feedforward(model_spec(mono), learned.reference, TS)
    assert np.array_equal(f_ctrl, mono.feedforward(learned.reference, TS)[0])


def test_state_round_trip_keeps_the_models_and_an_old_file_loads(learned, tmp_path):
    path = tmp_path / 'learner_state.npz'
    save_state(path, *learned.state())
    again = FeedforwardLearner.from_parameters(node_defaults('ilc_learner'), 2000.0)
    again.restore(*load_state(path))
    assert again.models.best == learned.models.best
    for name, fit in learned.models.fits.items():
        back = again.models.fits[name]
        assert back.spec == fit.spec and np.array_equal(back.theta, fit.theta)
        assert back.nonlinearity.parameters() == fit.nonlinearity.parameters()
        assert back.cv == fit.cv and back.std == fit.std
    r = learned.reference
    assert np.array_equal(compute_feedforward(again.chosen_feedforward(), r, TS)[0],
                          compute_feedforward(learned.chosen_feedforward(), r, TS)[0])
    arrays, header = learned.state()
    del header['models']  # a state file written before the models existed
    for entry in header['ilc_bf'].values():
        entry.pop('bases', None)
        entry.pop('nonlinearity', None)
    old = FeedforwardLearner.from_parameters(node_defaults('ilc_learner'), 2000.0)
    old.restore(arrays, header)
    assert old.models is None and old.wiener is not None
    header['models'] = {'models': learned.models.as_results()['models'], 'best_model': 'nope'}
    with pytest.raises(ValueError, match='best_model'):
        old.restore(arrays, header)
