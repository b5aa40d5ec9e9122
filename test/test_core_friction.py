"""
NOILC through Coulomb friction: the estimate, the time-varying update, closed loop.

The time-varying update is checked against the dense lifted oracle built column
by column from the time-varying model, and against the LTI solver when the
friction is zero; the estimate against the simulated truth of a friction plant
(a test may read it); closed loop, the issue's target on the 1 % plant.
"""

from dataclasses import replace

import numpy as np
from numpy.testing import assert_allclose
from wirebonder_ff.core.config import config_from_dict
from wirebonder_ff.core.friction import (ESTIMATE_CUTOFF, estimate_cutoff, estimate_friction,
                                         friction_damping, FrictionEstimate, FrictionNoilc,
                                         REST_STEP_WEIGHT)
from wirebonder_ff.core.noilc import NoilcSolver
from wirebonder_ff.core.nominal import NominalModel
from wirebonder_ff.core.sensitivity import ProcessSensitivity
from wirebonder_ff.offline_driver import OfflineDriver
from wirebonder_ff.oracles import dense_noilc, end_weights
from wirebonder_ff.plant_variants import config_for
from wirebonder_ff.reproduce import noise_floor_rms

CONFIG = config_from_dict({})
TS = CONFIG.plant.sample_time


def _solver(n_end=30):
    nominal = replace(NominalModel.from_plant_parameters(CONFIG.nominal_model),
                      servo_rate_hz=1.0 / TS)
    sp = ProcessSensitivity.from_nominal(nominal, CONFIG.gains, 2)
    return nominal, NoilcSolver(sp, 1e-4, end_samples=n_end, ramp_samples=10)


def _velocity_profile(n):
    """Return a y of moves (fast) and rests (slow), so that the damping switches."""
    t = np.arange(n) * TS
    return 5e-3 * (1.0 - np.cos(2.0 * np.pi * t / (n * TS))) * (np.sin(40.0 * t) > 0)


def test_time_varying_update_equals_dense_lifted_oracle():
    n = 240
    nominal, solver = _solver()
    est = FrictionEstimate(0.2, 1e-3, 5.0, 1000)
    fn = FrictionNoilc(nominal, CONFIG.gains, 2, est, solver)
    y = _velocity_profile(n)
    levels = np.rint(friction_damping(y, est, TS) * 32).astype(int)
    assert levels.min() == 0 and levels.max() == 32  # the model does vary
    rng = np.random.default_rng(3)
    e, f0 = 1e-6 * rng.standard_normal(n), 0.1 * rng.standard_normal(n)
    w = end_weights(n, 30, solver.end_weight, 10)
    # The step penalty at rest, in the units of wf (relative to max|SP_hat|^2).
    mu = REST_STEP_WEIGHT * levels / 32 * solver.wf / solver.wf_relative
    for slope in (None, 1.0 - 0.4 * rng.random(n)):  # with the saturation's slope too
        g = np.column_stack([fn.apply(levels, np.eye(n)[j], slope) for j in range(n)])
        ref = dense_noilc(g, e + g @ f0, solver.wf, 1.0, w, step=(mu, f0))
        out = fn.update(e, f0, y, TS, input_gain=slope)
        assert_allclose(out.f, ref, rtol=0, atol=1e-7 * np.max(np.abs(ref)))
        assert_allclose(out.predicted_error, e - g @ (out.f - f0), atol=1e-15)
    # Without the penalty the oracle's answer is another one (the penalty does act).
    plain = dense_noilc(g, e + g @ f0, solver.wf, 1.0, w)
    assert np.max(np.abs(plain - out.f)) > 1e-3 * np.max(np.abs(plain))


def test_the_model_along_a_trial_is_the_update_model():
    # What the late-command correction applies (corrected_error through the friction and
    # the slope) is the operator the update solves through, along the same trial.
    n = 240
    nominal, solver = _solver()
    est = FrictionEstimate(0.2, 1e-3, 5.0, 1000)
    fn = FrictionNoilc(nominal, CONFIG.gains, 2, est, solver)
    y = _velocity_profile(n)
    rng = np.random.default_rng(6)
    f, slope = rng.standard_normal(n), 1.0 - 0.4 * rng.random(n)
    levels = np.rint(friction_damping(y, est, TS) * 32).astype(int)
    for s in (None, slope):
        assert_allclose(fn.along(y, TS, s).apply(f), fn.apply(levels, f, s), rtol=0, atol=0)
    assert np.max(np.abs(fn.along(y, TS).apply(f) - solver.sp.apply(f))) > \
        0.1 * np.max(np.abs(solver.sp.apply(f)))  # not the LTI SP_hat


def test_a_constant_input_gain_is_a_weaker_motor():
    # Closed form: the loop with the plant input scaled by s is the loop of the model
    # with Kf scaled by s (P is linear in Kf), and the slope acts inside the loop.
    n = 300
    nominal, solver = _solver()
    fn = FrictionNoilc(nominal, CONFIG.gains, 2, None, solver)
    f = np.random.default_rng(5).standard_normal(n)
    weak = ProcessSensitivity.from_nominal(
        replace(nominal, motor_constant=0.6 * nominal.motor_constant), CONFIG.gains, 2)
    levels = fn.levels(np.zeros(n), TS)
    out = fn.apply(levels, f, np.full(n, 0.6))
    assert_allclose(out, weak.apply(f), rtol=0, atol=1e-9 * np.max(np.abs(out)))
    assert_allclose(fn.apply(levels, f), solver.sp.apply(f), rtol=0,
                    atol=1e-9 * np.max(np.abs(out)))
    # Not the open-loop scaling s SP f: the feedback makes up for part of the slope.
    assert np.max(np.abs(out - 0.6 * solver.sp.apply(f))) > 0.05 * np.max(np.abs(out))


def test_zero_friction_equals_the_lti_solver():
    n = 400
    nominal, solver = _solver()
    fn = FrictionNoilc(nominal, CONFIG.gains, 2, FrictionEstimate(0.0, 1e-3, 5.0, 1000),
                       solver)
    rng = np.random.default_rng(4)
    e, f0 = 1e-6 * rng.standard_normal(n), 0.1 * rng.standard_normal(n)
    ref = solver.update(e, f0).f
    out = fn.update(e, f0, _velocity_profile(n), TS).f
    assert_allclose(out, ref, rtol=0, atol=1e-8 * np.max(np.abs(ref)))


def test_estimate_finds_the_friction_and_none_without():
    for name, fraction in (('friction_5pct', 0.05), ('default', 0.0)):
        config = config_for(name)
        driver = OfflineDriver(config)
        rec = driver.backend.run(driver.learner.initial_spec())
        est = estimate_friction(rec.y, rec.u_applied, TS, driver.backend.delay_samples)
        p = config.plant
        if fraction:
            assert est.significant
            assert abs(est.coulomb_over_kf / (p.friction_coulomb / p.motor_constant) - 1) < 0.1
            assert abs(est.smoothing_velocity / p.friction_smoothing_velocity - 1) < 0.25
        else:
            assert not est.significant


def test_noilc_meets_the_floor_target_with_one_percent_friction():
    config = config_for('friction_1pct')
    results = {}
    for model in (True, False):
        driver = OfflineDriver(config)
        driver.learner.friction_model = model
        results[model] = min(driver.learner.run_ilc(driver.backend, 8))
    floor = noise_floor_rms(config, len(driver.backend.reference))
    assert results[True] <= 1.5 * floor < results[False]


def test_estimate_cutoff_stays_below_the_identified_modes():
    assert estimate_cutoff(TS) == ESTIMATE_CUTOFF == estimate_cutoff(TS, (0.0,))
    assert estimate_cutoff(TS, (800.0, 300.0)) == 0.5 * 300.0 / 1000.0  # half the lowest
    assert estimate_cutoff(TS, (5000.0,)) == ESTIMATE_CUTOFF


def test_a_flexible_mode_is_not_taken_for_friction():
    config = config_for('flex_300')
    driver = OfflineDriver(config)
    rec = driver.backend.run(driver.learner.initial_spec())
    delay = driver.backend.delay_samples
    # Passed at 600 Hz the 300 Hz mode reads as a Coulomb force; below it, it does not.
    assert estimate_friction(rec.y, rec.u_applied, TS, delay, ESTIMATE_CUTOFF).significant
    assert not estimate_friction(rec.y, rec.u_applied, TS, delay,
                                 estimate_cutoff(TS, (300.0,))).significant
