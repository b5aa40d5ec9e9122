"""
Feedforward models beyond the paper: drive-delay preview, ripple bases, the choice.

Closed forms: a NOILC result that is exactly a model's f through a delayed drive is
fitted back to its parameters only when F(theta) previews the drive delay, and the
controller applies that preview (``feedforward.preview_samples``); the ripple rows
and a ripple model's period and gains fitted back from its noise-free f; the
jackknife t of the added bases against its formula; the choice rule on stubs; the
learned_params.yaml of any model read back as the same controller feedforward.
"""

from dataclasses import replace

import numpy as np
from numpy.testing import assert_allclose
import pytest
from wirebonder_ff.core.bases import feedforward_basis, feedforward_operator, operator_jacobian
from wirebonder_ff.core.config import config_from_dict, feedforward_from, gains_from, task_from
from wirebonder_ff.core.feedforward import compute_feedforward, FeedforwardSpec, preview
from wirebonder_ff.core.feedforward_models import (CANDIDATES, DEFAULT_CANDIDATES, fit_model,
                                                   model_feedforward, ModelFit, ModelSpec,
                                                   with_ripple_period)
from wirebonder_ff.core.learning import FeedforwardLearner
from wirebonder_ff.core.model_choice import _best, significance
from wirebonder_ff.core.model_specs import controller_parameters, model_spec
from wirebonder_ff.core.parameter_table import check_value, node_defaults
from wirebonder_ff.core.reference import task_reference, TaskSpec
from wirebonder_ff.core.sensitivity import ProcessSensitivity
from wirebonder_ff.core.wiener import wiener_feedforward
from wirebonder_ff.learned_params import read_learned_params, write_spec_params
from wirebonder_ff.nodes.controller import trial_inputs

TS = 5e-4
THETA, PHI = [0.2, 0.06], 10.0


def _controller(**changes):
    values = node_defaults('controller')
    values.update({'task.distances': [0.01, 0.01, 0.01], 'task.accelerations':
                   [30.0, 55.0, 80.0]})
    values.update(changes)
    return values


def test_fit_previews_the_identified_drive_delay_and_the_controller_applies_it():
    drive = 2
    learner = FeedforwardLearner.from_parameters(
        {**node_defaults('ilc_learner'), 'fit.grid_points': 8,
         'fit.candidates': ['paper', 'linear']}, 2000.0)
    learner.nominal_model = replace(learner.nominal_model, delay_samples=drive)
    values = _controller()
    d = values['servo.delay_samples']
    r = task_reference(task_from(values), TS)
    # The ideal NOILC result of a loop with d + drive samples of delay: f leads r by both.
    f, _ = wiener_feedforward(THETA, PHI, feedforward_basis(preview(r, d + drive), TS))
    learner.reference, learner.feedforward = r, f
    wiener = learner.fit(TS, gains_from(values), d)
    assert np.allclose(wiener.theta, THETA, rtol=1e-6) and abs(wiener.phi / PHI - 1) < 1e-6
    assert wiener.preview_samples == drive and learner.models.best == 'paper'
    spec = learner.chosen_feedforward()
    params = controller_parameters(spec)
    assert params['feedforward.preview_samples'] == drive
    _, r_ctrl, f_ctrl, _ = trial_inputs({**values, **params}, TS)
    assert np.allclose(f_ctrl, f, rtol=0, atol=1e-9 * np.max(np.abs(f)))
    # Without the drive preview the same f is not the paper model's: theta is biased.
    learner.nominal_model = replace(learner.nominal_model, delay_samples=0)
    biased = learner.fit(TS, gains_from(values), d)
    assert abs(biased.theta[0] / THETA[0] - 1) > 0.05
    # ... and a spec without preview_samples is what the controller ran before.
    plain, _ = compute_feedforward(replace(spec, preview_samples=0), r, TS, d)
    assert np.max(np.abs(plain - f)) > 1e-3 * np.max(np.abs(f))


# ------------------------------------------------------------------- ripple bases

def _sp():
    config = config_from_dict({})
    return ProcessSensitivity.from_models(config.nominal_model, config.gains)


def test_ripple_rows_divide_the_others_exactly():
    r = task_reference(TaskSpec(), TS)
    bases = ('velocity', 'acceleration', 'ripple_sin', 'ripple_cos')
    rows = feedforward_basis(r, TS, bases, ripple_period=0.025)
    mid = 0.5 * (r + np.append(r[1:], r[-1]))
    assert_allclose(rows[2], np.sin(2 * np.pi * mid / 0.025), rtol=0, atol=1e-12)
    assert_allclose(rows[3], np.cos(2 * np.pi * mid / 0.025), rtol=0, atol=1e-12)
    theta = np.array([0.2, 0.06, 0.03, -0.04])
    x, jac = operator_jacobian(theta, rows, bases)
    den = 1 + 0.03 * rows[2] - 0.04 * rows[3]
    assert_allclose(x, (0.2 * rows[0] + 0.06 * rows[1]) / den, rtol=1e-13)
    assert np.array_equal(feedforward_operator(theta, rows, bases), x)
    for i in range(4):  # central differences
        step = np.zeros(4)
        step[i] = 1e-6 * max(abs(theta[i]), 1e-3)
        num = (operator_jacobian(theta + step, rows, bases)[0]
               - operator_jacobian(theta - step, rows, bases)[0]) / (2 * step[i])
        assert_allclose(jac[i], num, rtol=1e-6, atol=1e-9 * np.max(np.abs(num)))
    with pytest.raises(ValueError, match='ripple_period'):
        feedforward_basis(r, TS, ('ripple_sin',), ripple_period=0.0)


def test_fit_estimates_the_ripple_period_and_gains_of_a_ripple_model():
    """Noise-free f of a ripple model: the period and theta come back."""
    r = task_reference(TaskSpec(distances=(0.01, 0.01), accelerations=(40.0, 80.0)), TS)
    bases = ('velocity', 'acceleration', 'ripple_sin', 'ripple_cos')
    theta = np.array([0.2, 0.06, 0.03, -0.04])  # 5 % ripple at a 27 mm period
    f, _ = model_feedforward(r, TS, bases, theta, 'atanh', {'phi': 10.0}, ripple_period=0.027)
    fit = fit_model(_sp(), f, r, ModelSpec('ripple', bases, 'atanh'), grid_points=8)
    assert abs(fit.ripple_period / 0.027 - 1) < 1e-4
    assert_allclose(fit.theta, theta, rtol=1e-3)
    assert fit.n_parameters == 6 and fit.relative_cost < 1e-12
    back = ModelFit.from_dict('ripple', fit.as_dict())
    assert back.ripple_period == fit.ripple_period
    assert np.array_equal(back.feedforward(r, TS)[0], fit.feedforward(r, TS)[0])
    spec = model_spec(fit)
    assert spec.ripple_period == fit.ripple_period
    assert_allclose(compute_feedforward(spec, r, TS)[0], f, rtol=0, atol=1e-5 * np.ptp(f))


def test_a_given_ripple_period_is_used_and_not_estimated():
    """fit.ripple_period: the ripple models take it, theta comes back, a wrong one costs."""
    r = task_reference(TaskSpec(distances=(0.01, 0.01), accelerations=(40.0, 80.0)), TS)
    bases = ('velocity', 'acceleration', 'ripple_sin', 'ripple_cos')
    theta = np.array([0.2, 0.06, 0.03, -0.04])
    f, _ = model_feedforward(r, TS, bases, theta, 'atanh', {'phi': 10.0}, ripple_period=0.027)
    specs = with_ripple_period(DEFAULT_CANDIDATES, 0.027)
    for given, spec in zip(specs, DEFAULT_CANDIDATES):
        assert given == (replace(spec, ripple_period=0.027) if spec.ripple else spec)
        assert given.n_parameters == spec.n_parameters - int(spec.ripple)
    assert with_ripple_period(['ripple'], 0.0) == [CANDIDATES['ripple']]
    assert with_ripple_period([replace(CANDIDATES['ripple'], ripple_period=0.01)],
                              0.027)[0].ripple_period == 0.01  # its own period stays

    def learner(period):
        out = FeedforwardLearner.from_parameters(
            {**node_defaults('ilc_learner'), 'fit.grid_points': 8,
             'fit.candidates': ['paper', 'ripple'], 'fit.ripple_period': period}, 1 / TS)
        out.reference, out.feedforward = r, f
        out.fit(TS, gains_from(node_defaults('controller')), 0)
        return out.models

    right = learner(0.027)
    fit = right.fits['ripple']
    assert fit.ripple_period == 0.027 and fit.n_parameters == 5 and right.best == 'ripple'
    assert_allclose(fit.theta, theta, rtol=1e-6)
    assert fit.relative_cost < 1e-12 and 'ripple_period' not in fit.std
    wrong = learner(0.0297).fits['ripple']  # 10 % off: the fit cannot move it
    assert wrong.ripple_period == 0.0297 and wrong.relative_cost > 1e3 * fit.relative_cost
    for bad in (1e-9, -0.01, float('nan')):
        with pytest.raises(ValueError, match='ripple period'):
            with_ripple_period(DEFAULT_CANDIDATES, bad)
        with pytest.raises(ValueError, match='ripple period'):
            FeedforwardLearner.from_parameters(
                {**node_defaults('ilc_learner'), 'fit.ripple_period': bad}, 1 / TS)
    with pytest.raises(ValueError, match='fit.ripple_period = 1e-09 refused'):
        check_value('ilc_learner', 'fit.ripple_period', 1e-9)
    assert check_value('ilc_learner', 'fit.ripple_period', 0.0) == 0.0


# ------------------------------------------------------------------------- choice

def test_significance_is_the_jackknife_t_of_the_added_gains():
    folds = np.array([[0.2, 0.06, 1.0], [0.21, 0.06, 1.2], [0.2, 0.061, 0.8],
                      [0.19, 0.06, 1.1]])
    out = significance([0.2, 0.06, 1.05], folds, ('velocity', 'acceleration', 'coulomb'))
    dev = folds[:, 2] - folds[:, 2].mean()
    std = np.sqrt(3 / 4 * np.sum(dev ** 2))
    assert out['theta_t'][:2] == [None, None]
    assert_allclose(out['theta_t'][2], 1.05 / std, rtol=1e-12)
    assert_allclose(out['t_critical'], 3.182446305284263, rtol=1e-9)  # t_3, 97.5 %
    assert out['significant'] == (1.05 / std >= out['t_critical'])
    small = significance([0.2, 0.06, 0.1], folds, ('velocity', 'acceleration', 'coulomb'))
    assert not small['significant']
    pair = ('velocity', 'acceleration', 'ripple_sin', 'ripple_cos')  # one amplitude, phase
    folds4 = np.column_stack([folds, 1e-3 * folds[:, 2]])
    assert significance([0.2, 0.06, 1.05, 0.0], folds4, pair)['significant']
    assert not significance([0.2, 0.06, 0.1, 0.0], folds4, pair)['significant']


class _Fit:

    def __init__(self, cv, n, significant=True, spec=None, adequate=None):
        self.cv = {'relative': cv, 'significant': significant}
        if adequate is not None:
            self.cv['adequate'] = adequate
        self.n_parameters = n
        self.spec = spec if spec is not None else CANDIDATES['paper']


def test_choice_skips_insignificant_models_and_ties_within_the_noise():
    fits = {'paper': _Fit(1.0e-6, 3), 'jerk': _Fit(0.8e-6, 4),
            'coulomb': _Fit(0.5e-6, 4, False)}
    assert _best(fits, 0.05) == 'jerk'  # coulomb is lower but not significant
    assert _best(fits, 0.05, slack=0.19e-6) == 'jerk'
    assert _best(fits, 0.05, slack=0.21e-6) == 'paper'  # the gain is below the noise
    assert _best({'a': _Fit(1.0, 3, False), 'b': _Fit(2.0, 2, False)}, 0.05) == 'a'


def test_a_simulated_inverse_competes_only_after_coulomb_rows_and_when_adequate():
    inverse = CANDIDATES['inverse']
    rows = {'paper': _Fit(1.0e-6, 3), 'coulomb': _Fit(0.5e-6, 5, spec=CANDIDATES['coulomb'])}
    low = _Fit(1e-9, 5, spec=inverse, adequate=True)
    assert _best({**rows, 'inverse': low}, 0.05) == 'inverse'
    assert _best({**rows, 'inverse': _Fit(1e-9, 5, spec=inverse, adequate=False)},
                 0.05) == 'coulomb'
    no_friction = {'paper': _Fit(1.0e-6, 3), 'jerk': _Fit(0.8e-6, 4)}
    assert _best({**no_friction, 'inverse': low}, 0.05) == 'jerk'


# ------------------------------------------------------------ learned_params.yaml

def test_learned_params_file_runs_any_chosen_model_and_the_papers_in_its_old_form(tmp_path):
    ripple = FeedforwardSpec('wiener', theta=(0.2, 0.06, 1e-6, 0.03, -0.04),
                             bases=('velocity', 'acceleration', 'jerk', 'ripple_sin',
                                    'ripple_cos'), nonlinearity='algebraic', phi=11.0,
                             ripple_period=0.031, preview_samples=1)
    key, values = read_learned_params(write_spec_params(tmp_path / 'a.yaml', ripple))
    assert key == 'controller'
    assert feedforward_from({**node_defaults('controller'), **values}) == ripple
    paper = FeedforwardSpec('wiener', theta=(0.2, 0.06), phi=10.0)
    _, values = read_learned_params(write_spec_params(tmp_path / 'b.yaml', paper))
    assert values == {'feedforward.mode': 'wiener', 'feedforward.theta': [0.2, 0.06],
                      'feedforward.phi': 10.0}
    _, values = read_learned_params(write_spec_params(
        tmp_path / 'c.yaml', replace(paper, preview_samples=2)))
    assert values['feedforward.preview_samples'] == 2 and len(values) == 4


def test_fit_estimates_the_coulomb_smoothing_velocity():
    """Noise-free f with friction smoothed over 1 mm/s: the fit finds v_s, not 5 mm/s."""
    r = task_reference(TaskSpec(distances=(0.01, 0.01), accelerations=(40.0, 80.0)), TS)
    bases = ('velocity', 'acceleration', 'coulomb')
    theta = np.array([0.2, 0.06, 0.24])
    f, _ = model_feedforward(r, TS, bases, theta, 'atanh', {'phi': 10.0},
                             coulomb_velocity=1e-3)
    fixed = fit_model(_sp(), f, r, ModelSpec('c5', bases, 'atanh'), grid_points=8)
    fit = fit_model(_sp(), f, r, ModelSpec('c', bases, 'atanh', coulomb_velocity=0.0),
                    grid_points=8)
    assert abs(fit.coulomb_velocity / 1e-3 - 1) < 1e-3 and fixed.coulomb_velocity == 5e-3
    assert_allclose(fit.theta, theta, rtol=1e-3)
    assert fit.relative_cost < 1e-3 * fixed.relative_cost
    assert fit.n_parameters == fixed.n_parameters + 1
    back = ModelFit.from_dict('c', fit.as_dict())
    assert back.coulomb_velocity == fit.coulomb_velocity
    assert model_spec(fit).coulomb_velocity == fit.coulomb_velocity
