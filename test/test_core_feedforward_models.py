"""Feedforward model classes: bases, nonlinearities, the fit, the choice, ILC-BF with them."""

import functools
import math

import numpy as np
from numpy.testing import assert_allclose
import pytest
from scipy.signal import cont2discrete

from wirebonder_ff.core.bases import (_JERK_TAPS, _SNAP_TAPS, feedforward_basis,
                                      feedforward_operator)
from wirebonder_ff.core.config import config_from_dict
from wirebonder_ff.core.feedforward_models import (CANDIDATES, DEFAULT_CANDIDATES, fit_model,
                                                   model_feedforward, ModelFit, ModelSpec,
                                                   parse_candidate)
from wirebonder_ff.core.ilc_bf import BasisIlc, run_ilc_bf
from wirebonder_ff.core.model_choice import choose_model, move_windows
from wirebonder_ff.core.nonlinearity import (Algebraic, Atanh, Identity, make_nonlinearity,
                                             Monotone, MONOTONE_LIMIT)
from wirebonder_ff.core.plant_parameters import PlantParameters
from wirebonder_ff.core.reference import (quintic_duration, quintic_profile, task_reference,
                                          TaskSpec)
from wirebonder_ff.core.sensitivity import ProcessSensitivity
from wirebonder_ff.core.wiener import DOMAIN_MARGIN, fit_wiener, wiener_nonlinearity
from wirebonder_ff.oracles import lifted_sp

TS = 5e-4
CONFIG = config_from_dict({})
THETA = np.array([0.2, 0.06])      # d/Kf, m/Kf of the default plant
VA = ('velocity', 'acceleration')
VAC = VA + ('coulomb',)


@functools.lru_cache(maxsize=None)
def sp_hat():
    return ProcessSensitivity.from_models(CONFIG.nominal_model, CONFIG.gains)


@functools.lru_cache(maxsize=None)
def training_reference():
    return task_reference(TaskSpec(), TS)


# ----------------------------------------------------------------------------- bases

def test_default_basis_is_the_paper_basis_in_any_order():
    r = training_reference()
    default = feedforward_basis(r, TS)
    assert default.shape == (2, r.size)
    assert np.array_equal(feedforward_basis(r, TS, VA), default)
    assert np.array_equal(feedforward_basis(r, TS, ('acceleration', 'velocity')), default[::-1])
    five = feedforward_basis(r, TS, ('velocity', 'acceleration', 'coulomb', 'jerk', 'snap'))
    assert np.array_equal(five[:2], default)
    # At rest at both ends: every row is zero there (no samples outside the trial).
    assert np.all(five[:, :3] == 0.0) and np.all(five[:, -4:] == 0.0)


@pytest.mark.parametrize('ts', [1e-3, 5e-4])
def test_jerk_and_snap_of_polynomials_in_closed_form(ts):
    """ZOH-centred: D^n - (Ts^2/24) D^(n+2) at t_k + Ts/2, exact for low degrees."""
    t = np.arange(400) * ts
    tc = t + ts / 2.0
    inner = slice(4, -5)

    def rows(r):
        return feedforward_basis(r, ts, ('acceleration', 'jerk', 'snap'))

    a, j, s = rows(t ** 3 / 6.0)
    assert_allclose(j[inner], 1.0, rtol=1e-7)
    assert_allclose(s[inner], 0.0, atol=1e-3 / ts)
    a, j, s = rows(t ** 4 / 24.0)
    assert_allclose(a[inner], tc[inner] ** 2 / 2.0 - ts ** 2 / 24.0, rtol=1e-8)
    assert_allclose(j[inner], tc[inner], rtol=1e-7)
    assert_allclose(s[inner], 1.0, rtol=1e-5)
    _, j, s = rows(t ** 5 / 120.0)
    assert_allclose(j[inner], tc[inner] ** 2 / 2.0 - ts ** 2 / 24.0, rtol=1e-6)
    assert_allclose(s[inner], tc[inner], rtol=1e-5)
    _, _, s = rows(t ** 6 / 720.0)
    assert_allclose(s[inner], tc[inner] ** 2 / 2.0 - ts ** 2 / 24.0, rtol=1e-5)


def test_bases_of_a_quintic_move_in_closed_form():
    d, acc = 0.01, 50.0
    duration = quintic_duration(d, acc)
    n = int(duration / TS) + 20
    t = np.arange(n) * TS
    r = quintic_profile(t, d, duration)
    rows = feedforward_basis(r, TS, ('velocity', 'acceleration', 'jerk', 'snap', 'coulomb'),
                             coulomb_velocity=0.01)
    tau = (t + TS / 2.0) / duration
    # Derivatives of d tau^3 (10 - 15 tau + 6 tau^2).
    d1 = d * (30 * tau ** 2 - 60 * tau ** 3 + 30 * tau ** 4) / duration
    d2 = d * (60 * tau - 180 * tau ** 2 + 120 * tau ** 3) / duration ** 2
    d3 = d * (60 - 360 * tau + 360 * tau ** 2) / duration ** 3
    d4 = d * (-360 + 720 * tau) / duration ** 4
    d5 = d * 720.0 / duration ** 5
    k = np.arange(n)
    inner = (k >= 4) & (k + 5 < int(duration / TS))      # the stencils see one polynomial
    scale = [np.max(np.abs(v)) for v in (d1, d2, d3, d4)]
    assert_allclose(rows[1][inner], (d2 - TS ** 2 / 24.0 * d4)[inner], atol=1e-9 * scale[1])
    assert_allclose(rows[2][inner], (d3 - TS ** 2 / 24.0 * d5)[inner], atol=1e-7 * scale[2])
    assert_allclose(rows[3][inner], d4[inner], atol=1e-5 * scale[3])
    # velocity: the exact mean of r' over the hold interval.
    assert_allclose(rows[0][:-1], np.diff(r) / TS, rtol=1e-15)
    assert_allclose(rows[4], np.tanh(rows[0] / 0.01), rtol=1e-15)


@pytest.mark.parametrize('order,taps,lead', [(3, _JERK_TAPS, 3), (4, _SNAP_TAPS, 4)])
@pytest.mark.parametrize('theta', [0.08, 0.16, 0.32])
def test_jerk_and_snap_invert_the_zoh_chain_to_fourth_order(order, taps, lead, theta):
    """|G_n(z) T_n(z) - 1| = O((w Ts)^4) for the ZOH chain G_n of 1/s^n, like acceleration."""
    # ZOH of 1/s^n (Euler-Frobenius numerators), checked against cont2discrete at w Ts = 0.3.
    numerators = {3: [1.0, 4.0, 1.0], 4: [1.0, 11.0, 11.0, 1.0]}

    def zoh_chain(z):
        return TS ** order * np.polyval(numerators[order], z) / (
            math.factorial(order) * (z - 1.0) ** order)

    a = np.diag(np.ones(order - 1), 1)
    b = np.zeros((order, 1))
    b[-1] = 1.0
    c = np.zeros((1, order))
    c[0, 0] = 1.0
    ad, bd, cd, _, _ = cont2discrete((a, b, c, np.zeros((1, 1))), TS, 'zoh')
    z = np.exp(0.3j)
    assert (cd @ np.linalg.solve(z * np.eye(order) - ad, bd))[0, 0] == \
        pytest.approx(zoh_chain(z), rel=1e-6)

    def mismatch(th):
        z = np.exp(1j * th)
        g = zoh_chain(z)
        stencil = sum(tap * z ** (lead - j) for j, tap in enumerate(taps)) / TS ** order
        return abs(g * stencil - 1.0)

    err = mismatch(theta)
    assert err < 0.1 * theta ** 4
    assert err / mismatch(theta / 2.0) == pytest.approx(16.0, rel=0.05)


def test_basis_validation():
    r = training_reference()
    for bad in ((), ('velocity', 'velocity'), ('speed',), 'velocity'):
        with pytest.raises(ValueError, match='bases'):
            feedforward_basis(r, TS, bad)
    for vs in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ValueError, match='coulomb_velocity'):
            feedforward_basis(r, TS, VAC, coulomb_velocity=vs)
    with pytest.raises(ValueError, match='theta'):
        feedforward_operator([1.0, 2.0], feedforward_basis(r, TS, VAC))


# ----------------------------------------------------------------------- nonlinearities

def monotone_example():
    return Monotone([1.0, 2.5, 4.0], [0.2, 0.7, 1.6])


NONLINEARITY_CASES = [Atanh(5.0), Algebraic(5.0), monotone_example(), Identity()]


def test_inverse_identities():
    u = np.linspace(-15.0, 15.0, 601)               # inside the atanh guard
    phi = 5.0
    assert_allclose(Atanh(phi)(phi * np.tanh(u / phi))[0], u, rtol=1e-8, atol=1e-10)
    assert_allclose(Algebraic(phi)(u / np.sqrt(1.0 + (u / phi) ** 2))[0], u, rtol=1e-9,
                    atol=1e-12)
    assert_allclose(Atanh(math.inf)(u)[0], u) and Algebraic(math.inf)(u)[1] == 0
    # Monotone: its values at the knots are the trapezoid sums of the slopes (closed form).
    m = monotone_example()
    s = np.concatenate([[1.0], np.exp(m.log_slopes)])
    xk = np.concatenate([[0.0], m.knots])
    at_knots = np.concatenate([[0.0], np.cumsum(np.diff(xk) * (s[1:] + s[:-1]) / 2.0)])
    assert_allclose(m(xk)[0], at_knots, rtol=1e-14)
    assert_allclose(m(-xk)[0], -at_knots, rtol=1e-14)                 # odd
    assert m(np.array([5.0]))[0][0] == pytest.approx(at_knots[-1] + s[-1] * 1.0, rel=1e-14)
    x = np.linspace(-m.limit, m.limit, 4001)
    h = m(x)[0]
    assert np.all(np.diff(h) > 0.0)                                    # strictly increasing
    # Inverse by interpolation recovers x: h is invertible on its domain.
    assert_allclose(np.interp(h, h, x), x, atol=1e-12)
    assert_allclose(Monotone([2.0, 4.0])(x)[0], x, rtol=1e-15)         # q = 0: identity


@pytest.mark.parametrize('h', NONLINEARITY_CASES, ids=lambda h: h.name)
def test_derivatives_match_finite_differences(h):
    x = np.concatenate([np.linspace(-4.6, 4.6, 917), [0.0, 1e-3]])
    x = x[np.all(np.abs(x[:, None] - np.array([1.0, 2.5, 4.0])) > 1e-4, axis=1)]  # not on knots
    val, dh_dx, dh_dp, clipped = h.derivatives(x)
    assert clipped == 0
    assert_allclose(val, h(x)[0], rtol=1e-15)
    step = 1e-6
    fd = (h(x + step)[0] - h(x - step)[0]) / (2.0 * step)
    assert_allclose(dh_dx, fd, rtol=1e-6, atol=1e-8)
    p = h.vector
    assert dh_dp.shape == (p.size, x.size)
    for i in range(p.size):
        dp = 1e-6 * max(abs(p[i]), 1e-3)
        hi, lo = p.copy(), p.copy()
        hi[i] += dp
        lo[i] -= dp
        fd = (h.with_vector(hi)(x)[0] - h.with_vector(lo)(x)[0]) / (2.0 * dp)
        assert_allclose(dh_dp[i], fd, rtol=1e-5, atol=1e-7 * np.max(np.abs(fd)))


@pytest.mark.parametrize('cls', [Atanh, Algebraic])
def test_mu_derivative_at_the_linear_limit(cls):
    x = np.linspace(-3.0, 3.0, 61)
    _, dh_dx, dh_dmu, _ = cls(math.inf).derivatives(x)
    mu = 1e-7
    fd = (cls(1.0 / math.sqrt(mu))(x)[0] - x) / mu                     # one-sided
    assert_allclose(dh_dx, 1.0)
    assert_allclose(dh_dmu[0], fd, rtol=1e-4, atol=1e-9)


@pytest.mark.parametrize('h', NONLINEARITY_CASES[:3], ids=lambda h: h.name)
def test_domain_guard(h):
    bound = h.limit if isinstance(h, Monotone) else (1.0 - DOMAIN_MARGIN) * 5.0
    x = np.array([-np.inf, -2.0 * bound, -bound * 1.0001, -bound, 0.0, bound, 3.0 * bound,
                  np.inf])
    f, clipped = h(x)
    assert clipped == 5
    assert np.all(np.isfinite(f))
    assert f[0] == f[1] == f[2] == pytest.approx(f[3], rel=1e-3) and f[4] == 0.0
    assert f[-1] == f[-2] == -f[0] and f[5] == pytest.approx(f[-1], rel=1e-3)
    _, dh_dx, dh_dp, _ = h.derivatives(x)
    assert np.all(np.isfinite(dh_dx)) and np.all(np.isfinite(dh_dp))
    assert np.all(dh_dx[[0, 1, 2, 6, 7]] == 0.0)
    if isinstance(h, Atanh):
        assert_allclose(f, wiener_nonlinearity(x, 5.0)[0], rtol=0.0)   # the same guard


def test_parameters_round_trip_and_validation():
    for h in NONLINEARITY_CASES + [Atanh(math.inf)]:
        back = make_nonlinearity(h.name, h.parameters())
        assert type(back) is type(h) and back.parameters() == h.parameters()
        for v in h.parameters().values():
            assert v is None or isinstance(v, float) or all(isinstance(e, float) for e in v)
    assert make_nonlinearity('atanh').phi == math.inf
    with pytest.raises(ValueError, match='nonlinearity'):
        make_nonlinearity('tanh')
    for bad in ({'phi': 0.0}, {'phi': -1.0}, {'phi': math.nan}):
        with pytest.raises(ValueError, match='phi'):
            make_nonlinearity('algebraic', bad)
    for bad in ({}, {'knots': [1.0, 1.0]}, {'knots': [-1.0, 2.0]},
                {'knots': [1.0, 2.0], 'log_slopes': [0.0]},
                {'knots': [1.0, 2.0], 'log_slopes': [0.0, math.nan]}):
        with pytest.raises(ValueError, match='monotone'):
            make_nonlinearity('monotone', bad)
    assert MONOTONE_LIMIT > 1.0


# ------------------------------------------------------------------------------ fit

def synthetic(spec, h_true, theta_true, noise=0.0, seed=9):
    r = training_reference()
    x = feedforward_operator(theta_true, feedforward_basis(r, TS, spec.bases,
                                                           spec.coulomb_velocity or 5e-3))
    f, clipped = h_true(x)
    assert clipped == 0
    if noise:
        f = f + noise * np.random.default_rng(seed).standard_normal(f.size)
    return r, f


THETA_C = np.array([0.2, 0.06, 0.15])   # with a Coulomb term of 0.15 A (2.25 N at Kf 15)
RECOVERY_CASES = {
    'paper': (Atanh(8.0), THETA),
    'coulomb': (Atanh(8.0), THETA_C),
    'algebraic': (Algebraic(7.0), THETA),
    'coulomb_algebraic': (Algebraic(7.0), THETA_C),
    'linear': (Identity(), THETA),
}


@pytest.mark.parametrize('name', list(RECOVERY_CASES))
def test_fit_recovers_noise_free_parameters(name):
    spec = CANDIDATES[name]
    h_true, theta_true = RECOVERY_CASES[name]
    r, f = synthetic(spec, h_true, theta_true)
    fit = fit_model(sp_hat(), f, r, spec)
    assert_allclose(fit.theta, theta_true, rtol=1e-6)
    for k, v in h_true.parameters().items():
        assert (fit.nonlinearity.parameters()[k] is None) if v is None else \
            fit.nonlinearity.parameters()[k] == pytest.approx(v, rel=1e-6)
    assert fit.relative_cost < 1e-12 and fit.clipped == 0
    assert type(fit.nonlinearity) is type(h_true)


def test_monotone_fit_expresses_a_saturation_and_the_identity():
    spec = CANDIDATES['monotone']
    r, f = synthetic(spec, Identity(), THETA)
    fit = fit_model(sp_hat(), f, r, spec)
    assert_allclose(fit.theta, THETA, rtol=1e-6)
    assert_allclose(fit.nonlinearity.log_slopes, 0.0, atol=1e-6)
    r, f = synthetic(spec, Atanh(7.0), THETA)
    fit = fit_model(sp_hat(), f, r, spec)
    assert fit.relative_cost < 1e-5                          # 4 knots approximate the atanh
    assert_allclose(fit.theta, THETA, rtol=1e-2)             # ... to within a percent
    x = np.linspace(0.0, fit.nonlinearity.knots[-1], 200)
    assert_allclose(fit.nonlinearity(x)[0], Atanh(7.0)(x)[0], rtol=1e-2, atol=1e-3)
    assert set(fit.std) == {'theta', 'log_slopes'} and len(fit.std['log_slopes']) == 4


@pytest.mark.parametrize('name', ['paper', 'coulomb_algebraic'])
def test_fit_with_noise_is_within_its_standard_deviation(name):
    """
    White noise on f: the error is within 4 std of the sandwich covariance (lifted oracle).

    The reported std (``(J^T J)^-1 K / dof``, as fit_wiener) assumes a white filtered
    residual, which NOILC's data are close to (its f-noise is shaped by SP^-1); white
    noise on f itself is coloured by SP, and the reported std is then an underestimate.
    """
    spec = CANDIDATES[name]
    h_true, theta_true = RECOVERY_CASES[name]
    r = training_reference()
    g = lifted_sp(sp_hat(), r.size) / sp_hat().gain_scale
    noise = 0.02
    for seed in (1, 2):
        r, f = synthetic(spec, h_true, theta_true, noise=noise, seed=seed)
        fit = fit_model(sp_hat(), f, r, spec)
        basis = feedforward_basis(r, TS, spec.bases)
        _, dh_dx, dh_dp, _ = fit.nonlinearity.derivatives(feedforward_operator(fit.theta, basis))
        jac = g @ np.vstack([dh_dx * basis, dh_dp]).T
        inv = np.linalg.inv(jac.T @ jac)
        cov = inv @ (jac.T @ g) @ (g.T @ jac) @ inv * noise ** 2
        std = np.sqrt(np.diag(cov))
        for est, true, s in zip(fit.theta, theta_true, std):
            assert abs(est - true) < 4.0 * s
        std_phi = math.sqrt(cov[-1, -1]) * 0.5 * fit.nonlinearity.mu ** -1.5
        assert abs(fit.nonlinearity.phi - h_true.phi) < 4.0 * std_phi
        assert std_phi < 0.05 * h_true.phi             # the noise is not everything
        assert len(fit.std['theta']) == len(spec.bases) and fit.std['phi'] > 0.0


def test_the_paper_candidate_is_fit_wiener():
    r, f = synthetic(CANDIDATES['paper'], Atanh(9.0), THETA, noise=0.02)
    ref = fit_wiener(sp_hat(), f, r)
    fit = fit_model(sp_hat(), f, r, 'paper')
    assert_allclose(fit.theta, ref.theta, rtol=1e-7)        # the optimiser's tolerance
    assert fit.nonlinearity.phi == pytest.approx(ref.phi, rel=1e-7)
    assert fit.cost == pytest.approx(ref.cost, rel=1e-9)
    assert_allclose(fit.std['theta'], [ref.std['theta1'], ref.std['theta2']], rtol=1e-6)
    assert fit.std['phi'] == pytest.approx(ref.std['phi'], rel=1e-6)
    assert_allclose(fit.grid['cost'], ref.grid['cost'], rtol=1e-9)


def test_model_fit_round_trip_and_feedforward():
    spec = CANDIDATES['coulomb_algebraic']
    r, f = synthetic(spec, Algebraic(7.0), THETA_C)
    fit = fit_model(sp_hat(), f, r, spec)
    data = fit.as_dict()
    assert data['bases'] == list(VAC) and data['nonlinearity'] == 'algebraic'
    assert set(data['parameters']) == {'theta', 'phi'}
    back = ModelFit.from_dict('coulomb_algebraic', data)
    f_back, clipped = back.feedforward(r, TS)
    assert clipped == 0
    assert_allclose(f_back, f, rtol=1e-6, atol=1e-9)
    f2, _ = model_feedforward(r, TS, VAC, data['parameters']['theta'], 'algebraic',
                              {'phi': data['parameters']['phi']},
                              coulomb_velocity=data['fitted_coulomb_velocity'])
    assert np.array_equal(f2, f_back)
    # The paper's model through model_feedforward is the controller's Wiener feedforward.
    f3, c3 = model_feedforward(r, TS, VA, THETA, 'atanh', {'phi': 9.0})
    f4, c4 = wiener_nonlinearity(feedforward_operator(THETA, feedforward_basis(r, TS)), 9.0)
    assert np.array_equal(f3, f4) and c3 == c4
    with pytest.raises(ValueError, match='theta'):
        model_feedforward(r, TS, VAC, THETA, 'atanh', {'phi': 9.0})
    with pytest.raises(ValueError, match='theta'):
        ModelFit.from_dict('x', {**data, 'parameters': {'theta': [1.0], 'phi': 7.0}})


def test_candidate_parsing():
    assert parse_candidate('paper') is CANDIDATES['paper']
    spec = parse_candidate('fast=velocity+acceleration+jerk:algebraic')
    assert spec == ModelSpec('fast', ('velocity', 'acceleration', 'jerk'), 'algebraic')
    assert spec.n_parameters == 4 and CANDIDATES['coulomb_monotone'].n_parameters == 8
    assert parse_candidate('velocity+acceleration:identity').name == \
        'velocity+acceleration:identity'
    for bad in ('nothing', 'velocity+speed:atanh', 'velocity:tanh'):
        with pytest.raises(ValueError):
            parse_candidate(bad)
    assert [c.name for c in DEFAULT_CANDIDATES][:2] == ['paper', 'linear']


# --------------------------------------------------------------------------- choice

def test_move_windows_cover_the_moves():
    task = TaskSpec()
    r = task_reference(task, TS)
    windows = move_windows(r)
    assert len(windows) == len(task.distances)
    assert windows[0][0] == 0 and windows[-1][1] == r.size
    assert all(a[1] == b[0] for a, b in zip(windows, windows[1:]))
    for (a, b), acc in zip(windows, task.accelerations):     # each holds one move's peak
        peak = np.max(np.abs(feedforward_basis(r[a:b], TS, ('acceleration',))))
        assert peak == pytest.approx(acc, rel=0.02)


@functools.lru_cache(maxsize=None)
def chosen(name, noise):
    spec = CANDIDATES[name]
    h_true, theta_true = RECOVERY_CASES[name]
    r, f = synthetic(spec, h_true, theta_true, noise=noise)
    return choose_model(sp_hat(), f, r)


@pytest.mark.parametrize('name', ['coulomb', 'algebraic', 'coulomb_algebraic'])
def test_choice_picks_the_generating_class(name):
    choice = chosen(name, 0.005)
    assert choice.best == name
    res = choice.as_results()
    assert res['best_model'] == name
    # Without a closed-loop model the simulated inverse is left out, and said so.
    assert set(res['models']) == {c.name for c in DEFAULT_CANDIDATES if not c.simulated}
    assert 'left out' in res['model_choice']['criterion']
    for entry in res['models'].values():
        assert {'bases', 'nonlinearity', 'parameters', 'cost', 'cv', 'std'} <= set(entry)


def test_choice_does_not_pick_a_more_complex_class_on_the_papers_model():
    choice = chosen('paper', 0.005)
    assert choice.best == 'paper'
    cv = {k: v.cv['relative'] for k, v in choice.fits.items()}
    # The more complex classes that contain the paper's only tie with it.
    assert cv['coulomb'] >= cv['paper'] / 1.05
    assert cv['linear'] > 10.0 * cv['paper']


def test_choice_validation():
    r, f = synthetic(CANDIDATES['paper'], Atanh(8.0), THETA)
    with pytest.raises(ValueError, match='unique'):
        choose_model(sp_hat(), f, r, ['paper', 'paper'])
    with pytest.raises(ValueError, match='2 moves'):
        choose_model(sp_hat(), f, r, ['paper'], folds=[(0, r.size)])
    with pytest.raises(ValueError, match='fold'):
        choose_model(sp_hat(), f, r, ['paper'], folds=[(0, 10), (10, r.size + 1)])
    with pytest.raises(ValueError, match='weights'):
        fit_model(sp_hat(), f, r, 'paper', weights=np.zeros(r.size))


# --------------------------------------------------------------------------- ILC-BF

class _LinearLoop:
    """e = SP (x_needed - g(f)) with SP of a plant 8 % heavier than the model."""

    def __init__(self, r, bases, theta_true, g):
        truth = PlantParameters(mass=0.97, damping=3.0, i_max=math.inf)
        self.sp = ProcessSensitivity.from_models(truth, CONFIG.gains)
        self.x_needed = feedforward_operator(theta_true, feedforward_basis(r, TS, bases))
        self.g = g

    def __call__(self, f):
        e = self.sp.apply(self.x_needed - self.g(f))

        class Record:
            pass

        rec = Record()
        rec.e = e
        rec.rms_error = float(np.sqrt(np.mean(e * e)))
        return rec


@pytest.mark.parametrize('case', ['algebraic', 'monotone'])
def test_ilc_bf_with_a_fixed_nonlinearity_converges_to_the_true_theta(case):
    r = task_reference(TaskSpec(distances=(0.01,), accelerations=(70.0,)), TS)
    if case == 'algebraic':
        h, bases, theta_true = Algebraic(7.0), VAC, THETA_C * [1.0, 1.08, 1.0]

        def g(u):
            return u / np.sqrt(1.0 + (u / 7.0) ** 2)
    else:
        h, bases, theta_true = monotone_example(), VA, THETA * [1.0, 1.08]
        grid = np.linspace(-h.limit, h.limit, 200001)

        def g(u):
            return np.interp(u, h(grid)[0], grid)

    loop = _LinearLoop(r, bases, theta_true, g)
    theta0 = np.array(theta_true) * 0.9

    def runner(theta):
        f, clipped = model_feedforward(r, TS, bases, theta, h)
        assert clipped == 0
        return loop(f)

    res = run_ilc_bf(runner, sp_hat(), r, theta0, 8, bases=bases, nonlinearity=h)
    assert res.bases == bases and res.nonlinearity['name'] == h.name
    assert_allclose(res.theta, theta_true, rtol=1e-4)
    assert res.rms_error[-1] < 1e-3 * res.rms_error[0]
    learner = BasisIlc(sp_hat(), r, bases=bases)
    with pytest.raises(ValueError, match='theta'):
        learner.update(THETA, np.zeros(r.size)) if len(bases) == 3 else \
            learner.update(THETA_C, np.zeros(r.size))


# ------------------------------------------------------- simulated machines (truth only here)

def _quintic_derivatives(task, t):
    """r', r'', r'''' of a task at times t, from the polynomial (independent of the stencils)."""
    out = [np.zeros_like(t) for _ in range(3)]
    start = task.lead
    for d, a in zip(task.distances, task.accelerations):
        duration = quintic_duration(d, a)
        for sign in (1.0, -1.0):
            s = t - start
            tau = np.clip(s / duration, 0.0, 1.0)
            inside = (s > 0.0) & (s < duration)
            parts = (d * (30 * tau ** 2 - 60 * tau ** 3 + 30 * tau ** 4) / duration,
                     d * (60 * tau - 180 * tau ** 2 + 120 * tau ** 3) / duration ** 2,
                     d * (-360 + 720 * tau) / duration ** 4)
            for o, p in zip(out, parts):
                o += sign * np.where(inside, p, 0.0)
            start += duration + task.dwell
    return out


def inverse_plant_target(task, coulomb=0.0, shape='tanh', i_max=10.0, smoothing=0.01):
    """
    Return r and the f that makes the ZOH plant follow it: the true inverse (NOILC-like).

    Rigid body m = 0.9 kg, Kf = 15 N/A, d = 3 N s/m; force current at t_k + Ts/2 with
    the ZOH correction ``- Ts^2/24 r''''``; Coulomb friction ``F_c tanh(v / v_s)``;
    saturation tanh or algebraic, inverted in closed form.
    """
    r = task_reference(task, TS)
    v, a, snap = _quintic_derivatives(task, np.arange(r.size) * TS + TS / 2.0)
    x = (0.9 * (a - TS ** 2 / 24.0 * snap) + 3.0 * v + coulomb * np.tanh(v / smoothing)) / 15.0
    if shape == 'tanh':
        return r, i_max * np.arctanh(x / i_max)
    return r, x / np.sqrt(1.0 - (x / i_max) ** 2)


UNSEEN = (TaskSpec(distances=(0.005,), accelerations=(40.0,)),
          TaskSpec(distances=(0.02,), accelerations=(60.0,)),
          TaskSpec(distances=(0.003, 0.015), accelerations=(70.0, 30.0)),
          TaskSpec(distances=(0.01,), accelerations=(95.0,)))   # beyond the training task


@pytest.mark.parametrize('machine,kwargs,expected', [
    ('coulomb', {'coulomb': 2.0}, 'coulomb'),
    ('algebraic', {'shape': 'algebraic', 'i_max': 8.0}, 'algebraic'),
    ('both', {'coulomb': 2.0, 'shape': 'algebraic', 'i_max': 8.0}, 'coulomb_algebraic'),
])
def test_the_chosen_model_extrapolates_where_the_papers_cannot(machine, kwargs, expected):
    """Fitted and chosen on the training task, judged on references it never saw."""
    r, f = inverse_plant_target(TaskSpec(), **kwargs)
    choice = choose_model(sp_hat(), f, r)
    assert choice.best == expected

    def extrapolation_rms(fit):
        errs = []
        for task in UNSEEN:
            rt, ft = inverse_plant_target(task, **kwargs)
            e = sp_hat().apply(ft - fit.feedforward(rt, TS)[0])
            errs.append(np.mean(e * e))
        return math.sqrt(np.mean(errs))

    best = extrapolation_rms(choice.best_fit)
    assert best <= 0.25 * extrapolation_rms(choice.fits['paper'])
    assert best <= 0.05 * extrapolation_rms(choice.fits['linear'])
    # What is left is the same for every class: the target's ZOH discretisation.
    assert best <= 2.0 * extrapolation_rms_of_the_papers_model_on_the_papers_machine()


@functools.lru_cache(maxsize=None)
def extrapolation_rms_of_the_papers_model_on_the_papers_machine():
    r, f = inverse_plant_target(TaskSpec())
    fit = fit_model(sp_hat(), f, r, 'paper')
    errs = []
    for task in UNSEEN:
        rt, ft = inverse_plant_target(task)
        e = sp_hat().apply(ft - fit.feedforward(rt, TS)[0])
        errs.append(np.mean(e * e))
    return math.sqrt(np.mean(errs))
