"""Hammerstein plant: ZOH closed forms, saturation, simulation, validation."""

from dataclasses import replace
import math

import numpy as np
from numpy.testing import assert_allclose
import pytest
from scipy.linalg import expm
from scipy.signal import dlsim

from wirebonder_ff.core.plant import (continuous_model, discrete_model, HammersteinPlant,
                                      inverse_saturation, saturation)
from wirebonder_ff.core.plant_parameters import PlantParameters

LINEAR = PlantParameters(i_max=math.inf, noise_std=0.0, encoder_resolution=0.0)


def zoh_by_expm(a, b, ts):
    """ZOH by the matrix exponential of the augmented matrix ``[[A, B], [0, 0]]``."""
    n = a.shape[0]
    aug = np.zeros((n + 1, n + 1))
    aug[:n, :n] = a
    aug[:n, n:] = b
    e = expm(aug * ts)
    return e[:n, :n], e[:n, n:]


@pytest.mark.parametrize('rate', [500.0, 2000.0, 8000.0, 40000.0])
@pytest.mark.parametrize('mass', [0.05, 0.9, 12.0])
def test_zoh_double_integrator_closed_form(rate, mass):
    params = PlantParameters(mass=mass, motor_constant=15.0, damping=0.0,
                             servo_rate_hz=rate)
    a, b, c, _ = continuous_model(params)
    h = 1.0 / rate
    ad, bd, cd, dd = discrete_model(params)
    assert_allclose(ad, np.eye(2) + h * a, rtol=0, atol=1e-15)
    assert_allclose(bd, h * b + h ** 2 / 2.0 * a @ b, rtol=1e-13)
    assert_allclose(cd, [[1.0, 0.0]])
    assert_allclose(dd, [[0.0]])
    # Explicit entries: position gain h^2/2 Kf/m, velocity gain h Kf/m.
    assert_allclose(bd[:, 0], [h ** 2 / 2.0 * 15.0 / mass, h * 15.0 / mass], rtol=1e-13)


@pytest.mark.parametrize('rate', [1000.0, 2000.0, 10000.0])
@pytest.mark.parametrize('damping,flex', [(3.0, 0.0), (40.0, 0.0), (3.0, 300.0),
                                          (0.5, 120.0)])
def test_zoh_with_damping_and_flex_matches_expm(rate, damping, flex):
    params = PlantParameters(damping=damping, servo_rate_hz=rate, flex_frequency_hz=flex)
    a, b, c, d = continuous_model(params)
    ad, bd, cd, dd = discrete_model(params)
    ad_ref, bd_ref = zoh_by_expm(a, b, 1.0 / rate)
    assert_allclose(ad, ad_ref, rtol=1e-12, atol=1e-14)
    assert_allclose(bd, bd_ref, rtol=1e-12, atol=1e-18)
    assert_allclose(cd, c)
    assert_allclose(dd, d)


def test_continuous_model_dc_behaviour():
    """P(s) = Kf / (m s^2 + d s): velocity gain Kf/d in steady state."""
    params = PlantParameters(mass=0.9, motor_constant=15.0, damping=3.0)
    a, b, _, _ = continuous_model(params)
    # Velocity row of the steady state of a constant current: 0 = -d/m v + Kf/m.
    assert a[1, 1] * (15.0 / 3.0) + b[1, 0] == pytest.approx(0.0, abs=1e-12)
    flex = replace(params, flex_frequency_hz=200.0)
    a4, b4, c4, _ = continuous_model(flex)
    assert a4.shape == (4, 4) and c4[0, 2] == 1.0
    # The flexible mode has unit static gain: encoder position equals mass position.
    wn2 = (2.0 * math.pi * 200.0) ** 2
    assert a4[3, 0] == pytest.approx(wn2) and a4[3, 2] == pytest.approx(-wn2)


@pytest.mark.parametrize('i_max', [0.5, 10.0, 300.0])
def test_saturation_round_trip_and_limits(i_max):
    u = np.linspace(-5.0, 5.0, 2001) * i_max
    x = saturation(u, i_max)
    assert np.all(np.abs(x) < i_max)
    assert_allclose(inverse_saturation(x, i_max), u, rtol=1e-9, atol=1e-12 * i_max)
    # Odd, monotone, slope 1 at the origin (tanh'(0) = 1).
    assert_allclose(saturation(-u, i_max), -x)
    assert np.all(np.diff(x) > 0.0)
    eps = 1e-6 * i_max
    slope = (saturation(eps, i_max) - saturation(-eps, i_max)) / (2.0 * eps)
    assert slope == pytest.approx(1.0, abs=1e-10)
    assert saturation(1e6 * i_max, i_max) == pytest.approx(i_max, rel=1e-15)
    # Outside the domain the unguarded inverse is NaN or infinite, never a number.
    with np.errstate(invalid='ignore', divide='ignore'):
        outside = inverse_saturation(np.array([i_max, 1.5 * i_max]), i_max)
    assert not np.any(np.isfinite(outside))


def test_saturation_infinite_i_max_is_identity():
    u = np.array([-1e3, -1.0, 0.0, 2.5, 7e4])
    assert_allclose(saturation(u, math.inf), u)
    assert_allclose(inverse_saturation(u, math.inf), u)


def simulate(plant, u):
    """Measurements y_0 .. y_(N-1) for commands u_0 .. u_(N-1) (u_k applied after y_k)."""
    y = np.empty(len(u))
    for k, uk in enumerate(u):
        y[k] = plant.measurement
        plant.advance(uk)
    return y


@pytest.mark.parametrize('flex', [0.0, 250.0])
def test_linear_noise_free_step_response_equals_dlsim(flex):
    params = replace(LINEAR, flex_frequency_hz=flex)
    n = 3000
    u = np.full(n, 0.7)
    u[:10] = 0.0
    y = simulate(HammersteinPlant(params), u)
    ad, bd, cd, dd = discrete_model(params)
    _, y_ref, _ = dlsim((ad, bd, cd, dd, params.sample_time), u)
    assert_allclose(y, y_ref[:, 0], rtol=1e-12, atol=1e-12 * np.max(np.abs(y_ref)))


def test_saturated_plant_sees_tanh_of_the_command():
    params = replace(LINEAR, i_max=2.0)
    n = 400
    u = 3.0 * np.sin(np.arange(n) / 25.0)
    y = simulate(HammersteinPlant(params), u)
    ad, bd, cd, dd = discrete_model(params)
    _, y_ref, _ = dlsim((ad, bd, cd, dd, params.sample_time), 2.0 * np.tanh(u / 2.0))
    assert_allclose(y, y_ref[:, 0], rtol=1e-12, atol=1e-12 * np.max(np.abs(y_ref)))


@pytest.mark.parametrize('resolution', [5e-9, 1e-6])
def test_quantisation_puts_readings_on_the_grid(resolution):
    params = PlantParameters(noise_std=3e-8, encoder_resolution=resolution, seed=4)
    plant = HammersteinPlant(params)
    y = simulate(plant, 0.5 * np.sin(np.arange(2000) / 40.0))
    steps = y / resolution
    assert_allclose(steps, np.round(steps), rtol=0, atol=1e-6)
    # Rounded to the nearest count: the reading is within half a count of the truth
    # plus noise (checked without noise).
    clean = HammersteinPlant(replace(params, noise_std=0.0))
    for uk in np.linspace(0.0, 1.0, 300):
        clean.advance(uk)
        assert abs(clean.measurement - clean.position) <= 0.5 * resolution * (1 + 1e-12)


def test_noise_statistics_and_seeds():
    params = PlantParameters(noise_std=2e-8, encoder_resolution=0.0, seed=7)
    n = 10000  # more than one noise block of 4096

    def readings(p):
        plant = HammersteinPlant(p)
        return simulate(plant, np.zeros(n))

    first = readings(params)
    assert_allclose(readings(params), first, rtol=0, atol=0)
    other = readings(replace(params, seed=8))
    assert not np.allclose(other, first)
    # At rest with no command the reading is pure noise of the stated std.
    assert np.std(first) == pytest.approx(2e-8, rel=0.05)
    assert abs(np.mean(first)) < 5 * 2e-8 / math.sqrt(n)


def test_noise_block_size_does_not_change_the_sequence():
    params = PlantParameters(noise_std=1e-8, encoder_resolution=0.0, seed=3)
    u = np.sin(np.arange(1500) / 30.0)
    y1 = simulate(HammersteinPlant(params, noise_block=4096), u)
    y2 = simulate(HammersteinPlant(params, noise_block=333), u)
    assert_allclose(y1, y2, rtol=0, atol=0)


@pytest.mark.parametrize('bad', [math.nan, math.inf, -math.inf])
def test_non_finite_command_is_zero_and_counted(bad):
    plant = HammersteinPlant(LINEAR)
    ref = HammersteinPlant(LINEAR)
    for u in (1.0, 1.0, bad, 0.5, bad):
        plant.advance(u)
        ref.advance(0.0 if not math.isfinite(u) else u)
    assert plant.nonfinite_commands == 2
    assert ref.nonfinite_commands == 0
    assert plant.state == ref.state
    assert math.isfinite(plant.measurement)
    assert plant.sample == 5
    assert plant.time == pytest.approx(5 * LINEAR.sample_time)


@pytest.mark.parametrize('brake', [0.0, 150.0])
def test_dynamic_brake_is_viscous_damping_in_closed_form(brake):
    # Amplifier off: no current whatever u is, damping d + brake. A stage at v0 comes
    # to rest after v0 m / (d + brake), its velocity decaying with exp(-(d + b) t / m).
    params = replace(LINEAR, brake_damping=brake)
    plant = HammersteinPlant(params)
    plant.state = [1e-3, 0.2]
    n = 400
    for _ in range(n):
        plant.advance(12.0, braked=True)
    rate = (params.damping + brake) / params.mass
    t = n * params.sample_time
    assert_allclose(plant.state[1], 0.2 * math.exp(-rate * t), rtol=1e-9)
    assert_allclose(plant.state[0], 1e-3 + 0.2 / rate * (1.0 - math.exp(-rate * t)),
                    rtol=1e-9)
    ref = HammersteinPlant(LINEAR)
    ref.state = list(plant.state)
    plant.advance(1.0)  # commands again: the unbraked model, with current
    ref.advance(1.0)
    assert plant.state == ref.state


@pytest.mark.parametrize('field,value', [
    ('mass', -1.0), ('mass', 0.0), ('mass', math.nan), ('motor_constant', 0.0),
    ('i_max', -2.0), ('servo_rate_hz', 0.0), ('servo_rate_hz', -100.0),
    ('damping', -0.1), ('damping', math.inf), ('noise_std', -1e-9),
    ('encoder_resolution', math.nan), ('flex_frequency_hz', -1.0),
    ('flex_damping', -0.05), ('brake_damping', -1.0), ('brake_damping', math.inf),
])
def test_parameter_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        PlantParameters(**{field: value})


@pytest.mark.parametrize('flex', [1000.0, 1500.0])
def test_flex_mode_at_or_above_nyquist_is_refused(flex):
    with pytest.raises(ValueError, match='flex_frequency_hz.*Nyquist'):
        PlantParameters(servo_rate_hz=2000.0, flex_frequency_hz=flex)


def test_infinite_mass_is_refused():
    with pytest.raises(ValueError, match='finite'):
        PlantParameters(mass=math.inf)
