"""SP_hat as an operator: lifted Toeplitz oracle, adjoint, H-infinity scale, structure."""

from dataclasses import replace
import functools

import numpy as np
from numpy.testing import assert_allclose
import pytest
from scipy.linalg import svdvals
from scipy.sparse.linalg import svds

from wirebonder_ff.core.config import config_from_dict
from wirebonder_ff.core.feedback import pid_transfer_function, PidGains
from wirebonder_ff.core.plant import discrete_model
from wirebonder_ff.core.sensitivity import (closed_loop_process_sensitivity,
                                            ProcessSensitivity, StateSpaceFilter)
from wirebonder_ff.oracles import lifted, lifted_sp, markov_parameters

N = 2000
CONFIG = config_from_dict({})


def rel_err(x, ref):
    return float(np.max(np.abs(x - ref)) / np.max(np.abs(ref)))


@functools.lru_cache(maxsize=None)
def model(flex_hz=0.0):
    sp = ProcessSensitivity.from_models(replace(CONFIG.nominal_model, flex_frequency_hz=flex_hz),
                                        CONFIG.gains)
    return sp, lifted_sp(sp, N)


def signals():
    rng = np.random.default_rng(5)
    t = np.arange(N)
    return [rng.standard_normal(N),                      # white
            np.where((t > 300) & (t < 900), 1.0, 0.0),   # steps
            np.sin(2 * np.pi * t / 37.0) * np.exp(-t / 700.0)]


ACCURATE_FLEX = [0.0, 300.0]


@pytest.mark.parametrize('flex_hz', ACCURATE_FLEX)
def test_apply_equals_lifted_toeplitz_product(flex_hz):
    sp, g = model(flex_hz)
    for x in signals():
        assert rel_err(sp.apply(x), g @ x) <= 1e-9
    stacked = np.vstack(signals())
    assert rel_err(sp.apply(stacked), stacked @ g.T) <= 1e-9


@pytest.mark.parametrize('flex_hz', ACCURATE_FLEX)
def test_adjoint_equals_lifted_transpose(flex_hz):
    sp, g = model(flex_hz)
    for y in signals():
        assert rel_err(sp.adjoint(y), g.T @ y) <= 1e-9
    x, y = signals()[:2]
    assert float(y @ sp.apply(x)) == pytest.approx(float(sp.adjoint(y) @ x), rel=1e-9)


def test_apply_accurate_with_a_flexible_mode_near_nyquist():
    sp, g = model(900.0)
    assert rel_err(sp.apply(signals()[0]), g @ signals()[0]) <= 1e-9


@pytest.mark.parametrize('flex_hz', [0.0, 300.0])
def test_impulse_response_is_strictly_proper_markov_sequence(flex_hz):
    sp, _ = model(flex_hz)
    h = sp.impulse_response(300)
    assert h[0] == 0.0
    assert sp.d[0, 0] == 0.0
    ref = markov_parameters(sp.a, sp.b, sp.c, sp.d, 300)
    assert rel_err(h, ref) <= 1e-9
    assert sp.delay == 1


@pytest.mark.parametrize('flex_hz', ACCURATE_FLEX)
def test_gain_scale_bounds_the_lifted_singular_value(flex_hz):
    sp, g = model(flex_hz)
    # numpy.linalg.norm(g, 2) by Lanczos (the dense SVD of 2000 x 2000 takes seconds).
    sigma = float(svds(g, k=1, tol=1e-14, return_singular_vectors=False,
                       random_state=0)[0])
    assert sp.gain_scale >= sigma * (1.0 - 1e-12)
    assert sp.gain_scale <= 1.05 * sigma
    # sigma_max of the lifted operator grows with N towards the H-infinity norm.
    sigma_short = float(svdvals(g[:200, :200])[0])
    assert sigma_short <= sigma * (1.0 + 1e-12)
    assert float(svds(g[:200, :200], k=1, tol=1e-14, return_singular_vectors=False,
                      random_state=0)[0]) == pytest.approx(sigma_short, rel=1e-12)


def test_closed_loop_model_frequency_response():
    """The state-space SP equals P / (1 + P C) built from the pieces at points on |z| = 1."""
    params = replace(CONFIG.nominal_model, flex_frequency_hz=250.0)
    ts = params.sample_time
    ad, bd, cd, _ = discrete_model(params)
    b, a = pid_transfer_function(CONFIG.gains, ts)
    a_cl, b_cl, c_cl, d_cl = closed_loop_process_sensitivity(discrete_model(params), (b, a))
    assert d_cl[0, 0] == 0.0
    for w in np.linspace(0.01, 3.1, 25):
        z = np.exp(1j * w)
        p = (cd @ np.linalg.solve(z * np.eye(4) - ad, bd))[0, 0]
        c = np.polyval(b[::-1], 1 / z) / np.polyval(a[::-1], 1 / z)
        sp = (c_cl @ np.linalg.solve(z * np.eye(a_cl.shape[0]) - a_cl, b_cl))[0, 0]
        assert sp == pytest.approx(p / (1.0 + p * c), rel=1e-9)


@pytest.mark.filterwarnings('ignore:Badly conditioned filter coefficients')
def test_unstable_nominal_loop_is_refused():
    gains = PidGains(kp=0.0, ki=1e6, kd=0.0, tau=0.0)  # pure I on a double integrator
    with pytest.raises(ValueError, match='nominal closed loop is not usable'):
        ProcessSensitivity.from_models(CONFIG.nominal_model, gains)


def test_improper_plant_model_is_refused():
    a, b, c, _ = discrete_model(CONFIG.nominal_model)
    with pytest.raises(ValueError, match='strictly proper'):
        closed_loop_process_sensitivity((a, b, c, np.ones((1, 1))),
                                        pid_transfer_function(CONFIG.gains, 5e-4))


def random_stable(n, seed, biproper=False):
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    a = q @ np.diag(rng.uniform(-0.9, 0.95, n)) @ q.T
    b = rng.standard_normal((n, 1))
    c = rng.standard_normal((1, n))
    d = np.array([[0.7]]) if biproper else np.zeros((1, 1))
    return a, b, c, d


@pytest.mark.parametrize('n', [1, 2, 5])
@pytest.mark.parametrize('biproper', [False, True])
def test_state_space_filter_random_systems(n, biproper):
    a, b, c, d = random_stable(n, seed=10 * n + biproper, biproper=biproper)
    filt = StateSpaceFilter(a, b, c, d)
    g = lifted(markov_parameters(a, b, c, d, 400))
    x = np.random.default_rng(1).standard_normal(400)
    assert rel_err(filt.apply(x), g @ x) <= 1e-9
    assert rel_err(filt.adjoint(x), g.T @ x) <= 1e-9
    assert filt.delay == (0 if biproper else 1)
    assert filt.order == n


def test_state_space_filter_refuses_unstable():
    with pytest.raises(ValueError, match='unstable'):
        StateSpaceFilter([[1.0]], [[1.0]], [[1.0]], [[0.0]])


def test_apply_of_a_single_sample_signal():
    sp, _ = model(0.0)
    assert_allclose(sp.apply(np.ones(1)), [0.0])
