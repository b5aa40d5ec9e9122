"""
The learner on a machine that is not its own model (issue 10), in the core.

The nominal initial feedforward against its closed form, the identification of
a flexible plant on a SimulationBackend against the simulated truth, the
robustness filter designed from a measured FRF the rigid model does not fit
(delay), and the first trial of a heavy, weak axis.
"""

import functools
import math

from fixtures import small_config
import numpy as np
import pytest
from wirebonder_ff.core.bases import feedforward_basis
from wirebonder_ff.core.feedforward import preview
from wirebonder_ff.core.frf import IdentificationError
from wirebonder_ff.core.identify_run import (identification_from_state,
                                             identification_state, identify_settings,
                                             plan_excitations)
from wirebonder_ff.core.learning import FeedforwardLearner, LearningError
from wirebonder_ff.core.parameter_table import node_defaults
from wirebonder_ff.core.simulated_backend import SimulationBackend
from wirebonder_ff.offline_driver import OfflineDriver
from wirebonder_ff.plant_variants import config_for

SHORT_TASK = {'task.distances': [0.01], 'task.accelerations': [50.0], 'task.dwell': 0.01,
              'task.lead': 0.01, 'task.settle': 0.05}
FLEX = {'flex_frequency_hz': 420.0, 'flex_damping': 0.02, 'mass': 1.05,
        'motor_constant': 13.5}


def _driver(plant=None, learner=None, controller=SHORT_TASK):
    return OfflineDriver(small_config(controller, plant, learner))


@pytest.mark.parametrize('initial', ['nominal', 'zero'])
def test_the_first_trial_runs_the_nominal_rigid_body_feedforward(initial):
    driver = _driver(learner={'ilc.initial': initial, 'model.mass': 0.95,
                              'model.damping': 2.2, 'model.motor_constant': 14.0})
    records = []
    driver.learner.run_ilc(driver.backend, 1, progress=lambda j, rec: records.append(rec))
    rec = records[0]
    ts = driver.backend.sample_time
    # Closed form: f0 = (d/Kf) v + (m/Kf) a with the stencils of feedforward_basis, on
    # the reference previewed by the loop delay (servo.delay_samples) as the servo does.
    v, a = feedforward_basis(preview(rec.r, driver.backend.delay_samples), ts)
    expected = (2.2 / 14.0) * v + (0.95 / 14.0) * a if initial == 'nominal' else 0.0 * v
    np.testing.assert_allclose(rec.f, expected, rtol=0.0, atol=1e-12)
    if initial == 'nominal':
        assert np.max(np.abs(rec.f)) > 1.0        # a real feedforward (~3.6 A peak)
        settle = driver.backend.settle_samples
        # Zero at rest in the end window (past the stencil's reach of 3 samples).
        assert np.all(rec.f[-settle + 3:] == 0.0)
    with pytest.raises(ValueError, match='nominal or zero'):
        FeedforwardLearner(driver.learner.nominal_model, initial='feedback')


def test_a_heavy_weak_axis_does_not_abort_its_first_trial():
    config = config_for('heavy_weak')
    for initial, aborts in (('zero', True), ('nominal', False)):
        driver = OfflineDriver(config)
        driver.learner.initial = initial
        if aborts:
            with pytest.raises(LearningError, match='aborted'):
                driver.learner.run_ilc(driver.backend, 1)
        else:
            rms = driver.learner.run_ilc(driver.backend, 1)
            assert rms[0] < 0.1 * config['controller']['error_limit']


def test_the_excitation_goes_out_and_back_within_a_few_centimetres():
    out, back = plan_excitations(identify_settings({}), 5e-4, start=0.0, u_max=12.0)
    travel = out.r[-1] - out.r[0]
    assert 0.02 < travel < 0.04                       # 15 mm/s x 2.2 s
    assert back.r[-1] == pytest.approx(0.0, abs=1e-12)  # back where it started
    np.testing.assert_array_equal(out.f, back.f)      # the same multisine
    assert np.max(np.abs(out.f)) == pytest.approx(0.1 * 10.0)
    with pytest.raises(ValueError, match='band_hz'):
        identify_settings({'identify.band_hz': [900.0, 10.0]})


@functools.lru_cache(maxsize=None)
def _identified_flex():
    driver = _driver(plant=FLEX)
    result = driver.learner.identify(driver.backend)
    return driver, result


def test_identify_finds_mass_and_the_flexible_mode_of_the_machine():
    driver, result = _identified_flex()
    truth = FLEX['mass'] / FLEX['motor_constant']
    assert result.mass_over_kf == pytest.approx(truth, rel=0.02)
    assert len(result.flex_modes) == 1
    assert result.flex_modes[0][0] == pytest.approx(FLEX['flex_frequency_hz'], rel=0.03)
    # The learner takes it: Kf kept, m and d scaled with it, the mode in SP_hat.
    model = driver.learner.nominal_model
    kf = node_defaults('ilc_learner')['model.motor_constant']
    assert model.motor_constant == kf and model.mass == pytest.approx(kf * truth, rel=0.02)
    assert model.flex_frequency_hz == (result.flex_modes[0][0],)
    rigid = _driver().learner.process_sensitivity(5e-4, driver.backend.gains).order
    assert driver.learner.process_sensitivity(5e-4, driver.backend.gains).order == rigid + 2
    params = result.as_parameters()
    assert set(params) == {'model.mass', 'model.damping', 'model.flex_frequency_hz',
                           'model.flex_damping', 'model.delay_samples', 'model.current_loop_hz'}
    assert params['model.current_loop_hz'] == 0.0 == model.current_loop_hz
    assert params['model.delay_samples'] == 0 == result.delay_samples
    assert params['model.mass'] == model.mass and len(params['model.flex_damping']) == 1
    # Persisted with the learned state and restored.
    arrays, header = driver.learner.state()
    restored = FeedforwardLearner(model)
    restored.restore(arrays, header)
    np.testing.assert_array_equal(restored.identification.frf, result.frf)
    assert restored.identification.as_dict() == result.as_dict()
    arr, head = identification_state(result)
    with pytest.raises(ValueError, match='shape'):
        identification_from_state(arr[:3], head)


def test_noilc_after_identify_reports_its_robust_margin():
    driver, _ = _identified_flex()
    driver.learner.run_ilc(driver.backend, 2)
    report = driver.learner.robustness_report()
    assert report is not None and report['margin'] >= 0.1 and report['applied']
    assert report['wf_relative'] == driver.learner.wf_relative
    assert any(e.startswith('robustness filter') for e in driver.learner.events)


def test_a_drive_delay_is_identified_and_taken_into_sp_hat():
    driver = _driver(plant={'delay_samples': 2})
    result = driver.learner.identify(driver.backend)
    assert result.delay_samples == 2 and driver.learner.nominal_model.delay_samples == 2
    assert result.mass_over_kf == pytest.approx(0.9 / 15.0, rel=0.02)


def test_a_refused_fit_keeps_the_model_and_the_filter_uses_the_measured_frf():
    # A delay and an (unreasonably) strict misfit bound: the fit is refused. At the loop
    # delay 1 (measured there: at 2 the lighter damped loop leaves NOILC's own f ringing
    # in the end window, 1-10 % of its peak, so "near zero" below would not hold).
    driver = _driver(plant={'delay_samples': 1, 'servo.delay_samples': 1},
                     learner={'identify.max_fit_error': 1e-4},
                     controller={**SHORT_TASK, 'servo.delay_samples': 1})
    before = driver.learner.nominal_model
    with pytest.raises(IdentificationError, match='does not fit'):
        driver.learner.identify(driver.backend)
    assert driver.learner.nominal_model == before and driver.learner.identification is None
    assert driver.learner.measured_frf is not None
    driver.learner.run_ilc(driver.backend, 2)
    rf = driver.learner.robustness
    # Plain NOILC would not be robustly convergent against the measurement; Q is.
    assert rf.margin_without_filter < 0.0 and rf.cutoff_hz is not None
    assert rf.margin >= 0.1 and rf.cutoff_hz < 0.5 / driver.backend.sample_time
    assert driver.learner.robustness_report()['applied']
    # The end window keeps NOILC's own values (near zero), not the filter's smear.
    f = driver.learner.next_feedforward
    settle = driver.backend.settle_samples
    assert np.max(np.abs(f[-settle // 2:])) < 1e-3 * np.max(np.abs(f))
    assert math.isfinite(driver.learner.noilc_rms[-1])


def test_a_backend_without_excitation_trials_is_refused():
    class Plain:
        sample_time = 5e-4

    driver = _driver()
    with pytest.raises(LearningError, match='excitation'):
        driver.learner.identify(Plain())
    assert isinstance(driver.backend, SimulationBackend)
