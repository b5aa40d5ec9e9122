"""
NOILC: the O(N) solver against the dense lifted oracle and a plain-loop LQ, closed loop.

The dense oracle is ``f = (we G^T G + wf diag(w))^-1 we G^T b`` with G the lifted
SP_hat from Markov parameters iterated on the state space. Three nominal models
cover the solver's paths: the default PID (4 states, a transient longer than the
trial: time-varying gains only), a flexible mode (6 states) and a PID without
integrator (3 states, short transient: stationary bulk filters, modal free
response and hand-over state).
"""

from dataclasses import replace
import functools

from fixtures import noise_floor, shared_learner, small_config, TWO_MOVES
import numpy as np
from numpy.testing import assert_allclose
import pytest
from wirebonder_ff.core.config import config_from_dict
from wirebonder_ff.core.feedforward import FeedforwardSpec
from wirebonder_ff.core.learning import FeedforwardLearner
from wirebonder_ff.core.noilc import _chunked_scan, noilc_update, NoilcSolution, NoilcSolver
from wirebonder_ff.core.sensitivity import ProcessSensitivity
from wirebonder_ff.core.simulated_backend import SimulationBackend
from wirebonder_ff.oracles import dense_noilc, end_weights, lifted_sp, lq_tracking_loop, plain_scan

N = 2000
CONFIG = config_from_dict({})
MODELS = {
    'default': (CONFIG.nominal_model, CONFIG.gains),
    'flex': (replace(CONFIG.nominal_model, flex_frequency_hz=300.0), CONFIG.gains),
    'ki0': (CONFIG.nominal_model, replace(CONFIG.gains, ki=0.0)),
}
ORDERS = {'default': 4, 'flex': 6, 'ki0': 3}


def rel_err(x, ref):
    return float(np.max(np.abs(x - ref)) / np.max(np.abs(ref)))


@functools.lru_cache(maxsize=None)
def process_sensitivity(name):
    return ProcessSensitivity.from_models(*MODELS[name])


@functools.lru_cache(maxsize=None)
def lifted_model(name):
    return lifted_sp(process_sensitivity(name), N)


@functools.lru_cache(maxsize=None)
def gram(name):
    g = lifted_model(name)
    return g.T @ g


@functools.lru_cache(maxsize=None)
def solver(name, wf_relative, end_samples=0, end_weight=1e6, we=1.0):
    if (name, wf_relative, end_samples, end_weight, we) == ('default', 1e-6, 200, 1e6, 1.0):
        # The learner of the closed-loop tests holds this one (seconds to build).
        sp, s = shared_learner(CONFIG.nominal_model).model(CONFIG.plant.sample_time,
                                                           CONFIG.gains, end_samples)
        assert s.sp is sp and s.wf_relative == wf_relative and s.end_samples == end_samples
        return s
    return NoilcSolver(process_sensitivity(name), wf_relative, we, end_samples, end_weight)


def target(sp, n, seed=0):
    """Return a trial target b = e + SP f: a low-pass part plus white noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(n)
    drive = np.sin(2 * np.pi * t / 250.0) * (t < 0.8 * n) + 0.3 * rng.standard_normal(n)
    return sp.apply(drive) + 1e-6 * rng.standard_normal(n)


@pytest.mark.parametrize('end_samples', [0, 200])
@pytest.mark.parametrize('wf_relative', [1e-1, 1e-2, 1e-4, 1e-6])
@pytest.mark.parametrize('name', ['default', 'flex', 'ki0'])
def test_solve_equals_dense_lifted_oracle(name, wf_relative, end_samples):
    sp = process_sensitivity(name)
    assert sp.order == ORDERS[name]
    s = solver(name, wf_relative, end_samples)
    if name == 'ki0':
        assert s.transient < N  # the stationary bulk path is really exercised
    g = lifted_model(name)
    b = target(sp, N)
    f = s.solve(b)
    w = end_weights(N, end_samples, s.end_weight, s.ramp_samples)
    f_ref = dense_noilc(g, b, s.wf, s.we, w, gram(name))
    assert rel_err(f, f_ref) <= 1e-8
    assert s.wf == pytest.approx(wf_relative * s.we * sp.gain_scale ** 2, rel=1e-15)


@pytest.mark.parametrize('name', ['default', 'ki0'])
def test_solution_depends_on_wf_relative_only(name):
    sp = process_sensitivity(name)
    b = target(sp, N, seed=3)
    f1 = solver(name, 1e-2).solve(b)
    s3 = solver(name, 1e-2, we=3.5)
    assert s3.wf == pytest.approx(3.5 * solver(name, 1e-2).wf, rel=1e-15)
    assert rel_err(s3.solve(b), f1) <= 1e-12
    # And the dense oracle with the absolute weights agrees.
    f_ref = dense_noilc(lifted_model(name), b, s3.wf, 3.5, np.ones(N), gram(name))
    assert rel_err(f1, f_ref) <= 1e-8


def test_short_trials_and_trial_length_independence():
    """One solver serves every N: shorter and longer than the transient."""
    s = solver('ki0', 1e-2, 50)
    sp = process_sensitivity('ki0')
    for n in (1, 2, 7, s.transient, s.transient + 2, 700):
        b = target(sp, n, seed=n) if n >= 3 else np.full(n, 1e-6)
        g = lifted_sp(sp, n)
        f_ref = dense_noilc(g, b, s.wf, s.we, end_weights(n, min(50, n), s.end_weight))
        f = s.solve(b)
        if n == 1:  # h(0) = 0: the only sample has no effect on the error
            assert f[0] == 0.0 and f_ref[0] == 0.0
        else:
            assert rel_err(f, f_ref) <= 1e-8, n


def test_bulk_of_a_single_sample():
    s = solver('ki0', 1e-2, 50)
    sp = process_sensitivity('ki0')
    n = s.transient + 1
    b = target(sp, n, seed=1)
    f_ref = dense_noilc(lifted_sp(sp, n), b, s.wf, s.we,
                        end_weights(n, 50, s.end_weight, s.ramp_samples))
    assert rel_err(s.solve(b), f_ref) <= 1e-8


@pytest.mark.parametrize('name,wf_relative,end_samples,n', [
    ('ki0', 1e-2, 400, 200_000),
    ('default', 1e-1, 300, 20_000),
    ('default', 1e-2, 0, 20_000),
])
def test_long_trial_equals_plain_loop_lq(name, wf_relative, end_samples, n):
    """Long trials (bulk filters + tail) against the textbook finite-horizon LQ loop."""
    sp = process_sensitivity(name)
    s = solver(name, wf_relative, end_samples)
    assert s.transient < n
    b = target(sp, n, seed=7)
    f = s.solve(b)
    lam = s.wf / s.we * end_weights(n, end_samples, s.end_weight, s.ramp_samples)
    f_ref = lq_tracking_loop(sp.a, sp.b, sp.c, sp.d, b, lam)
    assert rel_err(f, f_ref) <= 1e-8


@pytest.mark.parametrize('n_state', [1, 3, 6])
@pytest.mark.parametrize('steps,chunk', [(0, None), (1, None), (1000, None), (1001, None),
                                         (1001, 1), (1001, 7), (1001, 1001), (1001, 5000)])
def test_chunked_scan_equals_plain_loop(n_state, steps, chunk):
    rng = np.random.default_rng(steps + n_state)
    ms = rng.standard_normal((max(steps, 1), n_state, n_state))
    ms *= 0.97 / np.linalg.norm(ms, 2, axis=(1, 2))[:, None, None]
    w = rng.standard_normal((steps, n_state))
    z0 = rng.standard_normal(n_state)

    def apply(t, z):  # M_t z for each chunk's m vectors (rows of z)
        return np.einsum('cij,cmj->cmi', ms[t], z)

    states, z_end = _chunked_scan(apply, w, z0, chunk)
    ref_states, ref_end = plain_scan(ms, w, z0)
    assert states.shape == (steps, n_state)
    assert_allclose(states, ref_states, rtol=1e-12, atol=1e-12)
    assert_allclose(z_end, ref_end, rtol=1e-12, atol=1e-12)


def test_update_predicted_error_and_next_feedforward():
    sp = process_sensitivity('ki0')
    s = solver('ki0', 1e-2, 200)
    rng = np.random.default_rng(2)
    e = target(sp, N, seed=4)
    f_j = 0.1 * rng.standard_normal(N)
    sol = s.update(e, f_j)
    assert isinstance(sol, NoilcSolution)
    g = lifted_model('ki0')
    assert_allclose(sol.predicted_error, e - g @ (sol.f - f_j), rtol=0,
                    atol=1e-9 * np.max(np.abs(e)))
    # f_{j+1} = argmin ||e - G (f - f_j)||^2 + wf/we ||f||_W^2 (eq. 8-9).
    f_ref = dense_noilc(g, e + g @ f_j, s.wf, s.we,
                        end_weights(N, 200, s.end_weight, s.ramp_samples),
                        gram('ki0'))
    assert rel_err(sol.f, f_ref) <= 1e-8
    assert sol.transient == min(s.transient, N)
    # The module-level helper is the same update with a fresh solver (no end window).
    assert rel_err(noilc_update(sp, e, f_j, 1e-2), solver('ki0', 1e-2).update(e, f_j).f) \
        <= 1e-12
    # The end window keeps f at zero there.
    assert np.max(np.abs(sol.f[-200:])) < 1e-3 * np.max(np.abs(sol.f))


@pytest.mark.parametrize('error,feedforward', [
    (np.ones(10), np.ones(11)),
    (np.ones((2, 10)), np.ones((2, 10))),
    (np.array([0.0, np.nan, 1.0]), np.zeros(3)),
    (np.zeros(3), np.array([0.0, np.inf, 1.0])),
])
def test_update_refuses_bad_input(error, feedforward):
    with pytest.raises(ValueError):
        solver('ki0', 1e-2).update(error, feedforward)


@pytest.mark.parametrize('kwargs,match', [
    ({'wf_relative': 0.0}, 'wf_relative'),
    ({'wf_relative': -1e-3}, 'wf_relative'),
    ({'wf_relative': np.nan}, 'wf_relative'),
    ({'wf_relative': np.inf}, 'wf_relative'),
    ({'wf_relative': 1e-2, 'we': 0.0}, 'we'),
    ({'wf_relative': 1e-2, 'end_samples': -1}, 'end_samples'),
    ({'wf_relative': 1e-2, 'end_weight': 0.5}, 'end_weight'),
])
def test_solver_refuses_bad_weights(kwargs, match):
    with pytest.raises(ValueError, match=match):
        NoilcSolver(process_sensitivity('ki0'), **kwargs)


@pytest.mark.parametrize('delay', [0, 1, 3])
def test_predicted_error_matches_the_next_trial_for_an_exact_linear_model(delay):
    """
    Sign conventions end to end: with SP_hat = SP the prediction is the next error.

    With a loop delay d the core loop applies u_k over [t_k+d, t_k+d+1] and SP_hat
    has z^-d: the prediction holds as tightly for every d.
    """
    loop = {'servo.delay_samples': delay}
    cfg = small_config(dict(TWO_MOVES, **loop),
                       {'noise_std': 0.0, 'encoder_resolution': 0.0, 'i_max': 1e6, **loop},
                       {'model.mass': 0.9, 'model.motor_constant': 15.0,
                        'model.damping': 3.0})
    backend = SimulationBackend(cfg)
    assert backend.delay_samples == delay
    sp = ProcessSensitivity.from_models(cfg.nominal_model, cfg.gains, delay)
    s = NoilcSolver(sp, 1e-2, end_samples=backend.settle_samples)
    rec = backend.run(FeedforwardSpec('none'))
    e0 = np.max(np.abs(rec.e))
    for j in range(4):
        sol = s.update(rec.e, rec.f)
        nxt = backend.run(FeedforwardSpec('ilc', signal=tuple(sol.f)))
        # The first trial (feedback only) ends off rest, which the lifted model
        # cannot know; once f is learned the trials repeat and the prediction holds.
        # (e_1 carries that initial-state response, so the second prediction does too).
        tol = 3e-3 if j < 2 else 1e-5
        assert np.max(np.abs(nxt.e - sol.predicted_error)) <= tol * e0
        rec = nxt


@pytest.fixture(scope='module')
def two_move_noilc():
    cfg = small_config(TWO_MOVES)
    learner = shared_learner(cfg.nominal_model)
    rms = learner.run_ilc(SimulationBackend(cfg), 10)
    return cfg, learner, list(learner.events), rms


def test_noilc_reaches_the_noise_floor_within_10_trials(two_move_noilc):
    cfg, learner, events, rms = two_move_noilc
    floor = noise_floor(cfg)
    assert 1.5e-8 < floor < 3e-8  # 20 nm encoder noise through S, plus quantisation
    assert rms[-1] <= 1.5 * floor
    assert rms[0] > 100 * floor   # the first trial: the nominal model's feedforward only
    assert events == []


def test_noilc_without_noise_keeps_decreasing():
    cfg = small_config(TWO_MOVES, {'noise_std': 0.0, 'encoder_resolution': 0.0})
    learner = shared_learner(cfg.nominal_model)
    assert isinstance(learner, FeedforwardLearner) and learner.wf_relative == 1e-6
    rms = np.array(learner.run_ilc(SimulationBackend(cfg), 10))
    assert len(learner.noilc_rms) == 10
    # Every trial improves by a large factor until the deterministic limit (the
    # wf bias and the 3 % model error) of a few nanometres is reached ...
    fast = rms > 1e-8
    # From the nominal feedforward (ilc.initial): 3 fast trials through the saturation's
    # slope (ilc.saturation_model), 4 through the linear SP_hat.
    assert fast[:3].all()
    ratios = rms[1:] / rms[:-1]
    assert np.all(ratios[fast[1:]] < 0.2)
    # ... where it stays: no trial-to-trial growth of the error.
    assert rms[-1] < 1e-8
    running_min = np.minimum.accumulate(rms)
    assert np.all(rms[1:] <= 1.05 * running_min[:-1])
