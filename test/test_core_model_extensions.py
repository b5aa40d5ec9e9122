"""
Feedforward models beyond the paper: drive-delay preview, more bases, the choice.

Closed forms: a NOILC result that is exactly a model's f through a delayed drive is
fitted back to its parameters only when F(theta) previews the drive delay, and the
controller applies that preview (``feedforward.preview_samples``).
"""

from dataclasses import replace

import numpy as np
from wirebonder_ff.core.bases import feedforward_basis
from wirebonder_ff.core.config import gains_from, task_from
from wirebonder_ff.core.feedforward import compute_feedforward, preview
from wirebonder_ff.core.learning import FeedforwardLearner
from wirebonder_ff.core.model_specs import controller_parameters
from wirebonder_ff.core.parameter_table import node_defaults
from wirebonder_ff.core.reference import task_reference
from wirebonder_ff.core.wiener import wiener_feedforward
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
