"""
NOILC through the saturation's slope: the fit against the simulated truth, closed loop.

The fit of :func:`~wirebonder_ff.core.saturation_slope.estimate_slope` is checked
against the slope of the simulated plant's saturation (a test may read the truth),
on a deep tanh, the algebraic and the tabulated shape; a saturation that is not
there is not found; closed loop, NOILC through the slope against NOILC through the
linear SP_hat on the deep saturation.
"""

import numpy as np
import pytest
from wirebonder_ff.core.friction import estimate_cutoff
from wirebonder_ff.core.saturation_slope import estimate_slope, SlopeEstimate
from wirebonder_ff.offline_driver import OfflineDriver
from wirebonder_ff.plant_variants import config_for
from wirebonder_ff.reproduce import noise_floor_rms


def _first_trial(name):
    config = config_for(name)
    driver = OfflineDriver(config)
    rec = driver.backend.run(driver.learner.initial_spec())
    return config, driver, rec


def _fit(driver, rec):
    m = driver.learner.nominal_model
    ts = driver.backend.sample_time
    return estimate_slope(rec.y, rec.u_applied, ts, driver.backend.delay_samples,
                          estimate_cutoff(ts), m.mass_over_kf, m.damping_over_kf)


def _true_slope(config, u):
    sat = config.plant.saturation
    h = 1e-5
    return (sat(u + h) - sat(u - h)) / (2.0 * h)


@pytest.mark.parametrize('name', ['saturation_deep', 'saturation_algebraic',
                                  'saturation_table'])
def test_the_fit_follows_the_true_slope(name):
    config, driver, rec = _first_trial(name)
    est = _fit(driver, rec)
    u = np.linspace(0.0, est.peak_command, 50)
    truth = _true_slope(config, u)
    assert est.significant and est.least_slope < 0.9
    # Normalised by c0: the model's own small-signal gain is kept (3 % off the truth's
    # here: the nominal model is not identified in this test).
    assert np.max(np.abs(est.slope(u) - truth / truth[0])) < 0.04


def test_lost_readings_are_bridged():
    # 0.5 % of the readings lost (the record holds the previous one, as the controller
    # records it): bridged, the fit is as close as with every reading.
    config, driver, rec = _first_trial('saturation_deep')
    full = _fit(driver, rec)
    n = rec.signals.shape[1]
    lost = np.sort(np.random.default_rng(2).choice(np.arange(30, n - 30), n // 200,
                                                   replace=False))
    y = rec.y.copy()
    for k in lost:
        y[k] = y[k - 1]
    m = driver.learner.nominal_model
    ts = driver.backend.sample_time
    args = (ts, driver.backend.delay_samples, estimate_cutoff(ts), m.mass_over_kf,
            m.damping_over_kf)
    bridged = estimate_slope(y, rec.u_applied, *args, lost_at=lost)
    held = estimate_slope(y, rec.u_applied, *args)
    u = np.linspace(0.0, full.peak_command, 50)
    assert np.max(np.abs(bridged.slope(u) - full.slope(u))) < 0.01
    assert np.max(np.abs(held.slope(u) - full.slope(u))) > \
        3.0 * np.max(np.abs(bridged.slope(u) - full.slope(u)))


def test_no_saturation_is_not_found():
    config = config_for('default')
    data = {node: {'ros__parameters': {}} for node in ('plant_simulator',)}
    data['plant_simulator']['ros__parameters']['i_max'] = 1e3
    from wirebonder_ff.core.config import config_from_dict
    config = config_from_dict(data)
    driver = OfflineDriver(config)
    rec = driver.backend.run(driver.learner.initial_spec())
    est = _fit(driver, rec)
    assert not est.significant and est.least_slope > 0.98


def test_the_slope_is_clipped_and_validated():
    est = SlopeEstimate((1.0, -2.0, 0.0), 5.0, 100)  # a fit that would turn negative
    assert est.slope(np.array([0.0, 5.0])) == pytest.approx([1.0, 0.2])
    with pytest.raises(ValueError, match='cutoff'):
        estimate_slope(np.zeros(200), np.ones(200), 5e-4, 0, 1.5, 0.06, 0.2)
    assert estimate_slope(np.zeros(10), np.ones(10), 5e-4, 0, 0.5, 0.06, 0.2) is None
    assert estimate_slope(np.zeros(200), np.zeros(200), 5e-4, 0, 0.5, 0.06, 0.2) is None


def test_noilc_through_the_slope_converges_in_fewer_trials():
    # Deep tanh (u / i_max ~ 0.75 at the peaks, slope 0.6): the linear SP_hat removes
    # about 60 % of the error there per trial, the slope-aware update nearly all.
    config = config_for('saturation_deep')
    best = {}
    for model in (True, False):
        driver = OfflineDriver(config)
        driver.learner.identify(driver.backend)  # the nominal model from the machine
        driver.learner.saturation_model = model
        best[model] = min(driver.learner.run_ilc(driver.backend, 4))
        if model:
            assert driver.learner.slope.significant
    floor = noise_floor_rms(config, len(driver.backend.reference))
    assert best[True] <= 1.5 * floor
    assert best[False] > 5.0 * floor
