"""
A first-order current loop in the learner's nominal model and its identification.

The model's FRF against scipy.signal (ZOH of ``wc / (s + wc) Kf / (m s^2 + d s)``, with a
flexible mode too), the lag identified from excitation trials on simulated plants
(1 and 3 kHz, and with a mode, a delay and another mass) against the simulated truth,
the ``model.current_loop_hz`` parameter and its persistence, and two of the hard test
plants of ``wirebonder_ff.plant_variants`` run offline (identification, then NOILC).
"""

import functools
import math

import numpy as np
import pytest
from scipy.signal import cont2discrete, freqz
from wirebonder_ff.core.config import config_from_dict, nominal_model_from
from wirebonder_ff.core.identify_run import identification_from_state, identification_state
from wirebonder_ff.core.nominal import discrete_frequency_response, NominalModel
from wirebonder_ff.core.plant import discrete_model
from wirebonder_ff.core.plant_parameters import PlantParameters
from wirebonder_ff.core.sensitivity import ProcessSensitivity
from wirebonder_ff.offline_driver import OfflineDriver
from wirebonder_ff.plant_variants import config_for
from wirebonder_ff.reproduce import FLOOR_TRIALS, noise_floor_rms

TS = 5e-4
FREQS = np.linspace(1.0, 990.0, 200)


def _scipy_frf(num, den):
    """ZOH of the continuous num/den at TS, evaluated at FREQS with freqz."""
    b, a, _ = cont2discrete((num, den), TS, method='zoh')
    return freqz(np.ravel(b), a, worN=FREQS, fs=1.0 / TS)[1]


@pytest.mark.parametrize('fc', [1000.0, 3000.0])
def test_the_lag_model_matches_scipy_signal(fc):
    m, kf, d = 0.9, 15.0, 3.0
    wc = 2.0 * math.pi * fc
    model = NominalModel(m, kf, d, servo_rate_hz=1.0 / TS, current_loop_hz=fc)
    expected = _scipy_frf([kf * wc], np.polymul([1.0, wc], [m, d, 0.0]))
    got = model.frequency_response(FREQS)
    np.testing.assert_allclose(got, expected, rtol=1e-6)
    # The lag is there: well below Nyquist it is the continuous one, -atan(f / fc).
    rigid = NominalModel(m, kf, d, servo_rate_hz=1.0 / TS).frequency_response(FREQS)
    low = FREQS < 150.0
    lag = np.angle(got[low] / rigid[low])
    np.testing.assert_allclose(lag, -np.arctan(FREQS[low] / fc), atol=0.1 * FREQS[-1] / fc)
    # With a mode in series too.
    wn, z = 2.0 * math.pi * 500.0, 0.02
    flex = NominalModel(m, kf, d, (500.0,), (z,), servo_rate_hz=1.0 / TS, current_loop_hz=fc)
    den = np.polymul(np.polymul([1.0, wc], [m, d, 0.0]), [1.0, 2.0 * z * wn, wn ** 2])
    np.testing.assert_allclose(flex.frequency_response(FREQS),
                               _scipy_frf([kf * wc * wn ** 2], den), rtol=1e-5)


def test_the_nominal_model_of_the_plant_equals_the_plant():
    params = PlantParameters(flex_frequency_hz=450.0, flex_damping=0.03,
                             current_loop_bandwidth_hz=2000.0)
    nominal = NominalModel.from_plant_parameters(params)
    assert nominal.current_loop_hz == 2000.0
    truth = discrete_frequency_response(discrete_model(params), FREQS, TS)
    np.testing.assert_allclose(nominal.frequency_response(FREQS), truth, rtol=1e-9)
    with pytest.raises(ValueError, match='current_loop_hz'):
        NominalModel(0.9, 15.0, 3.0, current_loop_hz=-1.0)


def test_the_parameter_builds_the_model_and_sp_hat():
    values = {'model.mass': 0.93, 'model.motor_constant': 14.6, 'model.damping': 2.5}
    assert nominal_model_from(values).current_loop_hz == 0.0
    model = nominal_model_from({**values, 'model.current_loop_hz': 1500.0}, 1.0 / TS)
    assert model.current_loop_hz == 1500.0
    gains = config_from_dict({}).gains
    rigid = ProcessSensitivity.from_nominal(nominal_model_from(values, 1.0 / TS), gains)
    assert ProcessSensitivity.from_nominal(model, gains).order == rigid.order + 1


@functools.lru_cache(maxsize=None)
def _identified(name):
    config = config_for(name)
    driver = OfflineDriver(config)
    return driver, driver.learner.identify(driver.backend), config.plant


@pytest.mark.parametrize('name', ['current_loop_1khz', 'current_loop_3khz', 'combined'])
def test_the_current_loop_is_identified(name):
    driver, res, p = _identified(name)
    assert res.mass_over_kf == pytest.approx(p.mass / p.motor_constant, rel=0.02)
    assert res.current_loop_hz == pytest.approx(p.current_loop_bandwidth_hz, rel=0.05)
    assert res.delay_samples == p.delay_samples
    assert res.fit_error < 0.05
    if p.flex_frequency_hz > 0.0:
        assert len(res.flex_modes) == 1
        assert res.flex_modes[0][0] == pytest.approx(p.flex_frequency_hz, rel=0.03)
    # The learner takes it (parameter, SP_hat) and stores it with the state.
    assert driver.learner.nominal_model.current_loop_hz == res.current_loop_hz
    assert res.as_parameters()['model.current_loop_hz'] == res.current_loop_hz
    assert res.as_dict()['current_loop_hz'] == res.current_loop_hz
    back = identification_from_state(*identification_state(res))
    assert back.current_loop_hz == res.current_loop_hz
    assert back.nominal_model() == res.nominal_model()


def test_no_lag_is_fitted_to_a_plant_without_one():
    _, res, _ = _identified('delay_1')
    assert res.current_loop_hz == 0.0 and res.delay_samples == 1


def test_noilc_meets_the_floor_on_the_identified_current_loop():
    driver, res, _ = _identified('current_loop_1khz')
    rms = driver.learner.run_ilc(driver.backend, FLOOR_TRIALS)
    floor = noise_floor_rms(driver.backend.config, len(driver.backend.reference))
    assert min(rms) <= 1.5 * floor
    assert not any('rolled back' in e for e in driver.learner.events)


def test_the_combined_plant_runs_without_an_aborted_trial():
    # Identification holds (above); NOILC runs every trial without an abort at the
    # default error limit and improves the first trial's error tenfold (it does not
    # reach the floor: friction and a saturation depth above 1, see docs/method.md).
    driver, _, _ = _identified('combined')
    records = []
    driver.learner.run_ilc(driver.backend, FLOOR_TRIALS,
                           progress=lambda j, rec: records.append(rec))
    assert len(records) == FLOOR_TRIALS
    assert not any(rec.meta.get('aborted') for rec in records)
    assert min(r.rms_error for r in records) < 0.1 * records[0].rms_error
