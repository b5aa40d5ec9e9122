"""Wiener feedforward: the basis, the guarded nonlinearity, the control-relevant fit."""

import functools
import math

import numpy as np
from numpy.testing import assert_allclose
import pytest
from scipy.signal import dlsim

from wirebonder_ff.core.bases import _ACCEL_TAPS, feedforward_basis, feedforward_operator
from wirebonder_ff.core.config import config_from_dict
from wirebonder_ff.core.plant import discrete_model
from wirebonder_ff.core.plant_parameters import PlantParameters
from wirebonder_ff.core.reference import task_reference, TaskSpec
from wirebonder_ff.core.sensitivity import ProcessSensitivity
from wirebonder_ff.core.wiener import (_Problem, control_relevant_cost, cost_landscape,
                                       DOMAIN_MARGIN, fit_linear, fit_wiener, wiener_feedforward,
                                       wiener_nonlinearity, WienerFit)
from wirebonder_ff.oracles import lifted_sp

TS = 5e-4
THETA = np.array([0.2, 0.06])  # d/Kf, m/Kf of the default plant
CONFIG = config_from_dict({})


@functools.lru_cache(maxsize=None)
def sp_hat():
    return ProcessSensitivity.from_models(CONFIG.nominal_model, CONFIG.gains)


@functools.lru_cache(maxsize=None)
def training_reference():
    task = TaskSpec(distances=(0.01, 0.01, 0.01), accelerations=(20.0, 50.0, 80.0))
    return task_reference(task, TS)


def test_basis_of_a_ramp():
    t = np.arange(200) * TS
    v, a = feedforward_basis(-0.5 + 3.0 * t, TS)
    assert_allclose(v[:-1], 3.0, rtol=1e-11)        # (r_k+1 - r_k) / Ts
    assert v[-1] == 0.0                              # extended by the end value
    assert_allclose(a[2:-3], 0.0, atol=1e-9)
    assert a[0] != 0.0 and a[-1] != 0.0              # the end extensions are kinks


@pytest.mark.parametrize('ts', [1e-3, 5e-4, 1e-4])
def test_basis_of_a_parabola_and_a_cubic(ts):
    t = np.arange(300) * ts
    v, a = feedforward_basis(t ** 2 / 2.0, ts)
    assert_allclose(a[2:-3], 1.0, rtol=1e-9)
    # v is centred on the ZOH interval: r'(t_k + Ts/2).
    assert_allclose(v[:-1], t[:-1] + ts / 2.0, rtol=1e-9, atol=1e-12)
    # The acceleration stencil is symmetric about k + 1/2 and exact for a cubic.
    _, a3 = feedforward_basis(t ** 3 / 6.0, ts)
    assert_allclose(a3[2:-3], t[2:-3] + ts / 2.0, rtol=1e-8)


def test_basis_shape_and_operator():
    r = training_reference()
    basis = feedforward_basis(r, TS)
    assert basis.shape == (2, r.size)
    assert_allclose(feedforward_operator(THETA, basis), THETA[0] * basis[0] + THETA[1] * basis[1])
    # A trial at rest at both ends needs no samples outside it.
    assert basis[:, 0].tolist() == [0.0, 0.0] and basis[:, -1].tolist() == [0.0, 0.0]
    for bad in (np.zeros(1), np.zeros((2, 5))):
        with pytest.raises(ValueError):
            feedforward_basis(bad, TS)


def zoh_double_integrator():
    params = PlantParameters(mass=0.9, motor_constant=15.0, damping=0.0, i_max=math.inf)
    return params, discrete_model(params)


@pytest.mark.parametrize('theta', [0.02, 0.04, 0.08, 0.16])
def test_acceleration_inverts_the_zoh_double_integrator_to_fourth_order(theta):
    """|P(z) (m/Kf) A(z) - 1| = O((w Ts)^4) (plain second difference: O(w Ts))."""
    params, (ad, bd, cd, _) = zoh_double_integrator()
    m_over_kf = params.mass / params.motor_constant

    def mismatch(th, taps_of_z):
        z = np.exp(1j * th)
        p = (cd @ np.linalg.solve(z * np.eye(2) - ad, bd))[0, 0]
        return abs(p * m_over_kf * taps_of_z(z) / TS ** 2 - 1.0)

    def core(z):  # tap j multiplies r_(k + 3 - j)
        return sum(tap * z ** (3 - j) for j, tap in enumerate(_ACCEL_TAPS))

    def plain(z):  # (r_k+2 - 2 r_k+1 + r_k), one sample of preview
        return z ** 2 - 2.0 * z + 1.0

    err, err_half = mismatch(theta, core), mismatch(theta / 2.0, core)
    assert err < 0.1 * theta ** 4
    assert err / err_half == pytest.approx(16.0, rel=0.05)
    assert mismatch(theta, plain) == pytest.approx(theta / 2.0, rel=0.05)


@pytest.mark.parametrize('acceleration', [20.0, 80.0, 300.0])
def test_zoh_double_integrator_tracks_the_reference(acceleration):
    params, (ad, bd, cd, dd) = zoh_double_integrator()
    r = task_reference(TaskSpec(distances=(0.01,), accelerations=(acceleration,)), TS)
    a = feedforward_basis(r, TS)[1]
    m_over_kf = params.mass / params.motor_constant

    def tracking_error(acc):
        _, y, _ = dlsim((ad, bd, cd, dd, TS), m_over_kf * acc)
        return float(np.max(np.abs(y[:, 0] - r)))

    ext = np.concatenate([r, np.full(2, r[-1])])
    plain = (ext[2:] - 2.0 * ext[1:-1] + ext[:-2]) / TS ** 2
    err = tracking_error(a)
    assert err <= 2e-4 * 0.01
    assert err <= 1e-2 * tracking_error(plain)


def test_wiener_nonlinearity_guard():
    phi = 4.0
    x = np.array([-10.0, -4.0, -3.999, -2.0, 0.0, 1.0, 3.99, 4.0, 5.0, np.inf])
    f, clipped = wiener_nonlinearity(x, phi)
    assert np.all(np.isfinite(f))
    bound = (1.0 - DOMAIN_MARGIN) * phi
    assert clipped == int(np.count_nonzero(np.abs(x) > bound)) == 6
    inside = np.abs(x) <= bound
    assert_allclose(f[inside], phi * np.arctanh(x[inside] / phi), rtol=1e-14)
    assert_allclose(np.abs(f[~inside]), phi * np.arctanh(1.0 - DOMAIN_MARGIN), rtol=1e-14)
    assert np.all(np.sign(f[~inside]) == np.sign(x[~inside]))
    # Inverse of the plant's saturation inside the domain.
    u = np.linspace(-8.0, 8.0, 101)
    assert_allclose(wiener_nonlinearity(phi * np.tanh(u / phi), phi)[0], u, rtol=1e-9,
                    atol=1e-12)
    f_lin, c_lin = wiener_nonlinearity(x[:-1], math.inf)
    assert_allclose(f_lin, x[:-1]) and c_lin == 0
    for bad in (0.0, -1.0, math.nan):
        with pytest.raises(ValueError, match='phi'):
            wiener_nonlinearity(x, bad)


def test_wiener_feedforward_is_h_of_the_linear_part():
    basis = feedforward_basis(training_reference(), TS)
    f, clipped = wiener_feedforward(THETA, 10.0, basis)
    assert clipped == 0
    assert_allclose(f, 10.0 * np.arctanh(feedforward_operator(THETA, basis) / 10.0))


def test_control_relevant_cost_equals_the_lifted_expression():
    sp = sp_hat()
    r = training_reference()[:1500]
    g = lifted_sp(sp, r.size)
    rng = np.random.default_rng(3)
    f_target = rng.standard_normal(r.size)
    f = rng.standard_normal((3, r.size))
    ref = [float(np.sum((g @ (f_target - row)) ** 2)) for row in f]
    assert_allclose(control_relevant_cost(sp, f_target, f), ref, rtol=1e-9)
    assert control_relevant_cost(sp, f_target, f[0]) == pytest.approx(ref[0], rel=1e-9)


def synthetic_target(phi_over_peak, noise=0.0):
    r = training_reference()
    basis = feedforward_basis(r, TS)
    x = feedforward_operator(THETA, basis)
    phi = phi_over_peak * np.max(np.abs(x))
    f, clipped = wiener_nonlinearity(x, phi)
    assert clipped == 0
    if noise:
        f = f + noise * np.random.default_rng(9).standard_normal(f.size)
    return r, f, phi


@pytest.mark.parametrize('phi_over_peak', [1.3, 1.9, 4.0])
def test_fit_wiener_recovers_noise_free_parameters(phi_over_peak):
    r, f, phi = synthetic_target(phi_over_peak)
    fit = fit_wiener(sp_hat(), f, r)
    assert fit.phi == pytest.approx(phi, rel=1e-6)
    assert_allclose(fit.theta, THETA, rtol=1e-6)
    assert fit.relative_cost < 1e-12
    assert fit.clipped == 0
    assert set(fit.std) == {'theta1', 'theta2', 'phi'}
    # The global search saw the optimum's basin: its best phi is a neighbour.
    grid_phi = np.asarray(fit.grid['phi'])
    best = grid_phi[int(np.argmin(fit.grid['cost']))]
    assert best / phi == pytest.approx(1.0, rel=0.25)


def test_fit_wiener_on_linear_data_goes_to_the_linear_limit():
    r = training_reference()
    f = feedforward_operator(THETA, feedforward_basis(r, TS))
    fit = fit_wiener(sp_hat(), f, r)
    assert fit.phi > 100.0 * np.max(np.abs(f))
    assert_allclose(fit.theta, THETA, rtol=1e-6)
    lin = fit_linear(sp_hat(), f, r)
    assert lin.phi == math.inf
    assert_allclose(lin.theta, THETA, rtol=1e-9)


def test_fit_linear_equals_the_normal_equations():
    sp = sp_hat()
    r, f, _ = synthetic_target(1.5, noise=0.05)
    g = lifted_sp(sp, r.size)
    phi_cols = g @ feedforward_basis(r, TS).T          # (N, 2): SP_hat Psi
    target = g @ f
    theta_ref = np.linalg.solve(phi_cols.T @ phi_cols, phi_cols.T @ target)
    fit = fit_linear(sp, f, r)
    assert_allclose(fit.theta, theta_ref, rtol=1e-8)
    res = target - phi_cols @ theta_ref
    assert fit.cost == pytest.approx(float(res @ res), rel=1e-8)
    assert fit.relative_cost == pytest.approx(float(res @ res) / float(target @ target),
                                              rel=1e-8)


def test_analytic_jacobian_matches_finite_differences():
    r, f, phi = synthetic_target(1.9, noise=0.02)
    prob = _Problem(sp_hat(), f, feedforward_basis(r, TS), DOMAIN_MARGIN)
    for p in (np.array([0.19, 0.061, 1.0 / phi ** 2]), np.array([0.2, 0.06, 0.0]),
              np.array([0.2, 0.06, 1e-4])):  # includes mu = 0 and the series branch
        _, jac, _ = prob.residual_and_jacobian(p[:2], p[2])
        steps = np.array([1e-6, 1e-7, 1e-6 / phi ** 2])
        for i, h in enumerate(steps):
            hi, lo = p.copy(), p.copy()
            hi[i] += h
            lo[i] -= h
            if lo[2] < 0.0:  # one-sided at the linear limit
                lo = p.copy()
                h = h / 2.0
            fd = (prob.residual_and_jacobian(hi[:2], hi[2])[0]
                  - prob.residual_and_jacobian(lo[:2], lo[2])[0]) / (2.0 * h)
            assert_allclose(jac[:, i], fd, rtol=1e-4, atol=1e-6 * np.max(np.abs(fd)))


def test_cost_landscape_minimum_is_the_fit_optimum():
    r, f, _ = synthetic_target(1.9, noise=0.03)   # a non-zero optimum
    sp = sp_hat()
    fit = fit_wiener(sp, f, r)
    assert fit.relative_cost > 1e-8
    phis = fit.phi * np.linspace(0.9, 1.1, 81)
    theta2s = fit.theta[1] * np.linspace(0.995, 1.005, 81)
    grid = cost_landscape(sp, f, r, fit.theta[0], phis, theta2s)
    assert grid.shape == (81, 81)
    assert grid.min() >= fit.cost * (1.0 - 1e-9)
    i, j = np.unravel_index(np.argmin(grid), grid.shape)
    assert phis[i] == pytest.approx(fit.phi, rel=0.0026)       # one grid step
    assert theta2s[j] == pytest.approx(fit.theta[1], rel=1.3e-4)
    # The landscape is the cost: one point recomputed by hand.
    h, _ = wiener_nonlinearity(fit.theta[0] * feedforward_basis(r, TS)[0]
                               + theta2s[7] * feedforward_basis(r, TS)[1], phis[5])
    assert grid[5, 7] == pytest.approx(control_relevant_cost(sp, f, h), rel=1e-12)
    # A coarse global grid over the whole range never beats the fit either.
    wide = cost_landscape(sp, f, r, fit.theta[0], np.geomspace(0.6, 60.0, 40) * np.max(f),
                          fit.theta[1] * np.linspace(0.8, 1.2, 41))
    assert wide.min() >= fit.cost * (1.0 - 1e-9)


def test_fit_as_dict_round_trip():
    r, f, _ = synthetic_target(1.9)
    fit = fit_wiener(sp_hat(), f, r)
    back = WienerFit.from_dict(fit.as_dict())
    assert_allclose(back.theta, fit.theta)
    assert back.phi == pytest.approx(fit.phi)
    lin = fit_linear(sp_hat(), f, r)
    assert lin.as_dict()['phi'] is None
    assert WienerFit.from_dict(lin.as_dict()).phi == math.inf


@pytest.mark.parametrize('func', ['fit_linear', 'fit_wiener', 'cost_landscape'])
@pytest.mark.parametrize('case', ['length', 'nan_f', 'inf_r', 'zero_f', '2d'])
def test_fits_refuse_bad_input(func, case):
    r = training_reference()
    f = synthetic_target(1.9)[1]
    if case == 'length':
        f = f[:-1]
    elif case == 'nan_f':
        f = f.copy()
        f[10] = np.nan
    elif case == 'inf_r':
        r = r.copy()
        r[5] = np.inf
    elif case == 'zero_f':
        f = np.zeros_like(f)
    else:
        f, r = np.vstack([f, f]), np.vstack([r, r])
    call = {'fit_linear': lambda: fit_linear(sp_hat(), f, r),
            'fit_wiener': lambda: fit_wiener(sp_hat(), f, r),
            'cost_landscape': lambda: cost_landscape(sp_hat(), f, r, 0.2, [10.0], [0.06])}
    with pytest.raises(ValueError):
        call[func]()


def test_fit_wiener_refuses_a_degenerate_grid():
    r, f, _ = synthetic_target(1.9)
    with pytest.raises(ValueError, match='grid_points'):
        fit_wiener(sp_hat(), f, r, grid_points=1)
