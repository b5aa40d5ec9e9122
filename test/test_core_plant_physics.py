"""Plant physics outside the model class: closed forms, solve_ivp references, validation."""

from dataclasses import replace
import math

import numpy as np
from numpy.testing import assert_allclose
import pytest
from scipy.integrate import solve_ivp
from scipy.signal import dlsim

from wirebonder_ff.core.config import config_from_dict
from wirebonder_ff.core.feedback import DiscreteFeedback
from wirebonder_ff.core.feedforward import compute_feedforward, FeedforwardSpec
from wirebonder_ff.core.plant import (continuous_model, discrete_model, HammersteinPlant,
                                      linear_part)
from wirebonder_ff.core.plant_parameters import PlantParameters
from wirebonder_ff.core.reference import task_reference
from wirebonder_ff.core.saturation import Saturation
from wirebonder_ff.core.servo import ServoController
from wirebonder_ff.core.trials import run_trial
from wirebonder_ff.plant_variants import config_for, VARIANTS

CLEAN = PlantParameters(noise_std=0.0, encoder_resolution=0.0)
TS = CLEAN.sample_time


def simulate(plant, u):
    """Noise-free positions y_0 .. y_N for commands u_0 .. u_(N-1)."""
    y = [plant.position]
    for uk in u:
        plant.advance(uk)
        y.append(plant.position)
    return np.array(y)


# --- saturation shapes -------------------------------------------------------------

def test_algebraic_saturation_closed_form():
    u = np.linspace(-60.0, 60.0, 1201)
    sat = Saturation('algebraic', 10.0)
    assert_allclose(sat(u), u / np.sqrt(1.0 + (u / 10.0) ** 2), rtol=1e-15)
    assert_allclose([sat.scalar(float(v)) for v in u], sat(u), rtol=1e-15)
    plant = HammersteinPlant(replace(CLEAN, saturation_shape='algebraic', i_max=4.0))
    assert plant.force_current(3.0) == pytest.approx(3.0 / math.sqrt(1.0 + 0.75 ** 2))


ONE_SIDED = ([0.0, 2.0, 4.0, 6.0, 8.0, 12.0], [0.0, 1.9, 3.5, 4.6, 5.3, 5.9])
TWO_SIDED = ([-6.0, -2.0, -0.5, 1.0, 3.0, 7.0], [-4.0, -1.8, -0.5, 0.9, 2.5, 4.4])


@pytest.mark.parametrize('table', [ONE_SIDED, TWO_SIDED])
def test_table_exact_at_knots_and_monotone_between(table):
    c, f = table
    sat = Saturation('table', table_current=c, table_force=f)
    assert_allclose(sat(np.array(c)), f, rtol=0, atol=1e-14)
    assert_allclose([sat.scalar(v) for v in c], f, rtol=0, atol=1e-14)
    u = np.linspace(c[0], c[-1], 20001)
    x = sat(u)
    assert np.all(np.diff(x) > 0.0)  # strictly increasing knots: no overshoot, no flat
    for lo, hi, flo, fhi in zip(c, c[1:], f, f[1:]):  # stays within each knot interval
        inside = x[(u >= lo) & (u <= hi)]
        assert inside.min() >= flo - 1e-12 and inside.max() <= fhi + 1e-12
    assert_allclose([sat.scalar(float(v)) for v in u[::97]], x[::97], rtol=1e-13, atol=1e-15)


def test_one_sided_table_is_odd_and_two_sided_is_not_mirrored():
    sat = Saturation('table', table_current=ONE_SIDED[0], table_force=ONE_SIDED[1])
    u = np.linspace(-20.0, 20.0, 801)
    assert_allclose(sat(-u), -sat(u), rtol=0, atol=1e-14)
    two = Saturation('table', table_current=TWO_SIDED[0], table_force=TWO_SIDED[1])
    assert two(-6.0) == pytest.approx(-4.0) and two(6.0) != pytest.approx(4.0)


@pytest.mark.parametrize('table', [ONE_SIDED, TWO_SIDED])
def test_table_beyond_the_ends_continues_with_the_end_slope(table):
    c, f = table
    sat = Saturation('table', table_current=c, table_force=f)
    eps = 1e-7
    for end, sign in ((c[-1], 1.0), (c[0], -1.0)):
        if end == 0.0:
            continue  # one-sided: below zero is the odd mirror (tested above)
        slope = (sat(end + sign * eps) - sat(end)) / (sign * eps)
        for far in (1.0, 5.0, 50.0):
            u = end + sign * far
            assert sat(u) == pytest.approx(sat(end) + slope * sign * far, rel=1e-6)
            assert sat.scalar(u) == pytest.approx(sat(u), rel=1e-14)
        # Continuous, once differentiable at the knot, and monotone.
        inner = (sat(end) - sat(end - sign * eps)) / (sign * eps)
        assert slope == pytest.approx(inner, rel=1e-4, abs=1e-6)
        assert slope >= 0.0


def test_table_in_the_plant_and_the_config():
    cfg = config_from_dict({'plant_simulator': {'ros__parameters': {
        'saturation.shape': 'table', 'saturation.table_current': ONE_SIDED[0],
        'saturation.table_force': ONE_SIDED[1]}}})
    plant = HammersteinPlant(replace(cfg.plant, noise_std=0.0, encoder_resolution=0.0))
    u = 7.0 * np.sin(np.arange(300) / 15.0)
    y = simulate(plant, u)
    params = cfg.plant
    ad, bd, cd, dd = discrete_model(params)
    _, y_ref, _ = dlsim((ad, bd, cd, dd, TS), params.saturation(u))
    assert_allclose(y[:-1], y_ref[:, 0], rtol=1e-12, atol=1e-12 * np.max(np.abs(y_ref)))


# --- current loop, delay: exact ZOH ------------------------------------------------

@pytest.mark.parametrize('bandwidth', [1000.0, 3000.0])
def test_current_loop_step_response_closed_form(bandwidth):
    # Rigid body without damping, x = I0 constant from t = 0, i(0) = 0:
    # i = I0 (1 - e^{-wt}), v = Kf/m I0 (t - (1 - e^{-wt}) / w),
    # p = Kf/m I0 (t^2 / 2 - t / w + (1 - e^{-wt}) / w^2).
    params = replace(CLEAN, damping=0.0, i_max=math.inf, current_loop_bandwidth_hz=bandwidth)
    plant = HammersteinPlant(params)
    n, i0 = 200, 1.5
    y = simulate(plant, np.full(n, i0))
    w = 2.0 * math.pi * bandwidth
    t = np.arange(n + 1) * TS
    g = params.motor_constant / params.mass * i0
    p = g * (t ** 2 / 2.0 - t / w + (1.0 - np.exp(-w * t)) / w ** 2)
    assert_allclose(y, p, rtol=1e-10, atol=1e-18)
    assert plant.state[-1] == pytest.approx(i0 * (1.0 - math.exp(-w * n * TS)), rel=1e-12)
    assert plant.state[1] == pytest.approx(g * (t[-1] - (1.0 - math.exp(-w * t[-1])) / w),
                                           rel=1e-10)


@pytest.mark.parametrize('delay', [1, 2, 5])
@pytest.mark.parametrize('extra', [{}, {'current_loop_bandwidth_hz': 2000.0,
                                        'flex_frequency_hz': 400.0}])
def test_delay_is_an_exact_shift_of_the_inputs(delay, extra):
    base = replace(CLEAN, **extra)
    u = 4.0 * np.sin(np.arange(400) / 9.0) + 1.0
    y0 = simulate(HammersteinPlant(base), u)
    yd = simulate(HammersteinPlant(replace(base, delay_samples=delay)), u)
    assert np.all(yd[:delay + 1] == 0.0)
    assert_allclose(yd[delay:], y0[:len(y0) - delay], rtol=0, atol=0)
    # The linear truth with its delay states gives the same response.
    params = replace(base, delay_samples=delay, i_max=math.inf)
    ad, bd, cd, dd = discrete_model(params)
    assert ad.shape[0] == continuous_model(params)[0].shape[0] + delay
    _, y_ref, _ = dlsim((ad, bd, cd, dd, TS), u)
    y_lin = simulate(HammersteinPlant(params), u)
    assert_allclose(y_lin[:-1], y_ref[:, 0], rtol=1e-11, atol=1e-11 * np.max(np.abs(y_ref)))


def test_brake_with_current_loop_and_delay():
    params = replace(CLEAN, current_loop_bandwidth_hz=1500.0, delay_samples=2,
                     friction_coulomb=0.5)
    plant = HammersteinPlant(params)
    for _ in range(50):
        plant.advance(2.0)
    v0 = plant.state[1]
    assert v0 > 0.0
    for _ in range(400):
        plant.advance(9.0, braked=True)  # ignored: no current, brake and friction stop it
    assert plant.state[-1] == 0.0 and abs(plant.state[1]) < 1e-4 * v0
    plant.advance(1.0)
    plant.advance(1.0)  # the delay line was fed zeros while braked
    assert plant.state[-1] == 0.0
    plant.advance(1.0)
    assert plant.state[-1] > 0.0


# --- friction and ripple: Lawson RK4 against solve_ivp -----------------------------

def reference_solution(params, x_held, z0=None):
    """Dense solve_ivp (DOP853, rtol 1e-12) of the full ODE, x held per sample."""
    a, b, c, _ = continuous_model(params)
    lag = params.current_loop_bandwidth_hz > 0.0
    ripple = params.motor_constant * params.ripple_amplitude / params.mass
    k = 2.0 * math.pi / params.ripple_period
    fc = params.friction_coulomb / params.mass
    vs = params.friction_smoothing_velocity

    def rhs(_t, z, w):
        dz = a @ z + b[:, 0] * w
        dz[1] += ripple * math.sin(k * z[0]) * (z[-1] if lag else w) - fc * math.tanh(z[1] / vs)
        return dz

    z = np.zeros(a.shape[0]) if z0 is None else np.array(z0, dtype=float)
    y = [c[0] @ z]
    for w in x_held:
        z = solve_ivp(rhs, (0.0, params.sample_time), z, args=(w,), method='DOP853',
                      rtol=1e-12, atol=1e-16).y[:, -1]
        y.append(c[0] @ z)
    return np.array(y), z


def test_coulomb_friction_constant_force_closed_form():
    # Moving one way (v > 0 throughout, v >> v_s so tanh = 1 to 1e-40) under a constant
    # force: m dv/dt = Kf x - d v - F_c, v = v_inf + (v0 - v_inf) e^{-d t / m}.
    params = replace(CLEAN, i_max=math.inf, friction_coulomb=2.0,
                     friction_smoothing_velocity=1e-3)
    plant = HammersteinPlant(params)
    v0, x = 0.5, 1.0
    plant.state = [0.0, v0]
    n = 600
    y = simulate(plant, np.full(n, x))
    m, d, kf = params.mass, params.damping, params.motor_constant
    v_inf = (kf * x - params.friction_coulomb) / d
    t = np.arange(n + 1) * TS
    tau = m / d
    p = v_inf * t + (v0 - v_inf) * tau * (1.0 - np.exp(-t / tau))
    assert_allclose(y, p, rtol=0, atol=1e-12)
    assert plant.state[1] == pytest.approx(v_inf + (v0 - v_inf) * math.exp(-t[-1] / tau),
                                           rel=1e-12)


@pytest.mark.parametrize('extra', [
    {'friction_coulomb': 3.6},
    {'friction_coulomb': 0.72, 'friction_smoothing_velocity': 5e-4},
    {'ripple_amplitude': 0.05, 'ripple_period': 0.02},
    {'ripple_amplitude': 0.05, 'ripple_period': 0.02, 'current_loop_bandwidth_hz': 3000.0},
    {'friction_coulomb': 2.0, 'ripple_amplitude': 0.03, 'current_loop_bandwidth_hz': 2000.0,
     'flex_frequency_hz': 500.0, 'flex_damping': 0.02, 'delay_samples': 1},
])
def test_closed_loop_trial_matches_solve_ivp(extra):
    """A closed-loop trial (two moves, reversals, dwells) within 0.5 nm of solve_ivp."""
    params = replace(CLEAN, **extra)
    cfg = config_from_dict({'controller': {'ros__parameters': {
        'task.distances': [0.01, 0.01], 'task.accelerations': [50.0, 80.0]}}})
    r = task_reference(cfg.task, TS)
    f, _ = compute_feedforward(FeedforwardSpec('linear', theta=(0.2, 0.06)), r, TS)

    def controller():
        return ServoController(DiscreteFeedback.from_gains(cfg.gains, TS), 12.0, math.inf)

    class Reference:
        """The same plant by solve_ivp, sample by sample (same delay, saturation)."""

        def __init__(self):
            self.z, self.measurement, self.line = None, 0.0, [0.0] * params.delay_samples

        def advance(self, u, braked=False):
            self.line.append(u)
            w = params.saturation.scalar(self.line.pop(0))
            y, self.z = reference_solution(params, [w], self.z)
            self.measurement = float(y[-1])
            return self.measurement

    plant = HammersteinPlant(params)
    assert plant.substeps == params.substeps >= 8
    rec = run_trial(plant, controller(), r, f)
    ref = run_trial(Reference(), controller(), r, f)
    assert np.max(np.abs(rec.e)) > 1e-5  # the trial does move and err
    assert np.max(np.abs(rec.e - ref.e)) < 5e-10  # a tenth of the 5 nm encoder step


def test_lawson_scheme_is_fourth_order():
    params = replace(CLEAN, friction_coulomb=1.0, ripple_amplitude=0.05, ripple_period=0.02,
                     i_max=math.inf, current_loop_bandwidth_hz=2000.0)
    u = 3.0 * np.sin(np.arange(200) / 12.0) + 0.5
    y_ref, _ = reference_solution(params, u)
    errors = [np.max(np.abs(simulate(HammersteinPlant(params, substeps=m), u) - y_ref))
              for m in (2, 4, 8)]
    assert errors[0] / errors[1] > 10.0 and errors[1] / errors[2] > 10.0  # 2^4 = 16


def test_ripple_without_current_is_no_force_and_with_it_matches_kf_of_x():
    params = replace(CLEAN, i_max=math.inf, damping=0.0, ripple_amplitude=0.2,
                     ripple_period=0.01)
    plant = HammersteinPlant(params)
    plant.state = [0.0025, 0.0]  # sin(2 pi p / P) = 1: Kf(p) = 1.2 Kf
    plant.advance(0.0)
    assert plant.state == [0.0025, 0.0]
    plant.advance(1e-3)  # tiny move: a = 1.2 Kf x / m to 1e-6
    acc = 2.0 * (plant.state[0] - 0.0025) / TS ** 2
    assert acc == pytest.approx(1.2 * params.motor_constant * 1e-3 / params.mass, rel=1e-6)


def test_the_ripple_phase_shifts_the_force_constant():
    # phase pi / 2 at p = 0: Kf(0) = Kf (1 + a).
    params = replace(CLEAN, i_max=math.inf, damping=0.0, ripple_amplitude=0.2,
                     ripple_period=0.01, ripple_phase=math.pi / 2)
    plant = HammersteinPlant(params)
    plant.advance(1e-3)
    acc = 2.0 * plant.state[0] / TS ** 2
    assert acc == pytest.approx(1.2 * params.motor_constant * 1e-3 / params.mass, rel=1e-6)
    with pytest.raises(ValueError, match='ripple_phase'):
        replace(CLEAN, ripple_phase=math.nan)


# --- defaults, linear part, validation ---------------------------------------------

def test_defaults_are_the_exact_zoh_path():
    params = config_from_dict({}).plant
    assert params.substeps == 1 and not params.nonlinear_dynamics
    plant = HammersteinPlant(params)
    assert not hasattr(plant, '_props') and plant._delay == []
    ad, bd, cd, dd = discrete_model(params)
    assert ad.shape == (2, 2)
    assert linear_part(params) == params


def test_linear_part_drops_only_friction_and_ripple():
    params = replace(CLEAN, friction_coulomb=2.0, ripple_amplitude=0.03, delay_samples=2,
                     current_loop_bandwidth_hz=1000.0, flex_frequency_hz=400.0)
    lin = linear_part(params)
    assert lin.friction_coulomb == 0.0 and lin.ripple_amplitude == 0.0
    assert (lin.delay_samples, lin.current_loop_bandwidth_hz, lin.flex_frequency_hz) == \
        (2, 1000.0, 400.0)
    assert not lin.nonlinear_dynamics


@pytest.mark.parametrize('field,value', [
    ('saturation_shape', 'cubic'), ('friction_coulomb', -1.0), ('friction_coulomb', math.nan),
    ('friction_smoothing_velocity', 0.0), ('ripple_amplitude', 1.0),
    ('ripple_amplitude', -0.1), ('ripple_period', 0.0), ('ripple_period', math.inf),
    ('current_loop_bandwidth_hz', -5.0), ('delay_samples', -1), ('delay_samples', 1.5),
    ('delay_samples', True),
])
def test_physics_parameter_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        PlantParameters(**{field: value})


def test_too_small_smoothing_velocity_is_refused():
    with pytest.raises(ValueError, match='friction_smoothing_velocity.*sub-steps'):
        PlantParameters(friction_coulomb=3.6, friction_smoothing_velocity=1e-6)


@pytest.mark.parametrize('current,force,match', [
    ([0.0], [0.0], 'table_current.*at least 2'),
    ([0.0, 1.0, 2.0], [0.0, 1.0], 'table_force.*equally long'),
    ([0.0, 2.0, 1.0], [0.0, 1.0, 2.0], 'table_current.*strictly increasing'),
    ([0.0, 1.0, 2.0], [0.0, 1.0, 1.0], 'table_force.*strictly increasing'),
    ([0.0, 1.0, math.inf], [0.0, 1.0, 2.0], 'table_current.*finite'),
    ([0.0, 1.0, 2.0], [0.0, math.nan, 2.0], 'table_force.*finite'),
    ([1.0, 2.0, 3.0], [0.0, 1.0, 2.0], 'table_current.*zero'),
])
def test_table_validation(current, force, match):
    with pytest.raises(ValueError, match=match):
        PlantParameters(saturation_shape='table', table_current=tuple(current),
                        table_force=tuple(force))
    data = {'plant_simulator': {'ros__parameters': {
        'saturation.shape': 'table', 'saturation.table_current': current,
        'saturation.table_force': force}}}
    with pytest.raises(ValueError, match='table'):
        config_from_dict(data)


@pytest.mark.parametrize('name,value', [
    ('saturation.shape', 'cubic'), ('friction.coulomb', -1.0),
    ('force_ripple.amplitude', 1.0), ('current_loop.bandwidth_hz', -1.0),
    ('delay_samples', -1), ('delay_samples', 1.0), ('friction.smoothing_velocity', 0.0),
])
def test_config_refuses_bad_physics_parameters(name, value):
    with pytest.raises(ValueError, match=name.replace('.', r'\.')):
        config_from_dict({'plant_simulator': {'ros__parameters': {name: value}}})


def test_config_maps_every_physics_parameter():
    values = {'saturation.shape': 'algebraic', 'friction.coulomb': 1.5,
              'friction.smoothing_velocity': 2e-3, 'force_ripple.amplitude': 0.04,
              'force_ripple.period': 0.025, 'current_loop.bandwidth_hz': 1200.0,
              'delay_samples': 2}
    p = config_from_dict({'plant_simulator': {'ros__parameters': values}}).plant
    assert (p.saturation_shape, p.friction_coulomb, p.friction_smoothing_velocity,
            p.ripple_amplitude, p.ripple_period, p.current_loop_bandwidth_hz,
            p.delay_samples) == tuple(values.values())


@pytest.mark.parametrize('v', VARIANTS, ids=lambda v: v.name)
def test_every_plant_variant_is_a_valid_config(v):
    cfg = config_for(v)
    for name, value in v.plant.items():
        assert cfg['plant_simulator'][name] == value
    for name, value in v.learner.items():
        assert cfg['ilc_learner'][name] == value
