"""The simulated inverse of the rigid body with friction, its closed loop and its fit."""

import functools
import math

import numpy as np
from numpy.testing import assert_allclose
import pytest
from scipy.integrate import solve_ivp
from scipy.signal import cont2discrete, dlsim

from wirebonder_ff.core import simulated_inverse as si
from wirebonder_ff.core.closed_loop_model import ClosedLoopModel
from wirebonder_ff.core.feedforward import compute_feedforward, FeedforwardSpec, preview
from wirebonder_ff.core.feedforward_models import (CANDIDATES, fit_model, ModelFit,
                                                   parse_candidate, predicted_error)
from wirebonder_ff.core.ilc_bf import BasisIlc, run_ilc_bf
from wirebonder_ff.core.model_choice import ADEQUACY, choose_model
from wirebonder_ff.core.model_specs import controller_parameters, model_spec
from wirebonder_ff.core.reference import task_reference
from wirebonder_ff.core.sensitivity import ProcessSensitivity
from wirebonder_ff.core.simulated_backend import SimulationBackend
from wirebonder_ff.core.simulated_inverse import inverse_jacobian, simulated_inverse
from wirebonder_ff.plant_variants import config_for, variant

TS = 5e-4
VAC = ('velocity', 'acceleration', 'coulomb')
# friction_5pct of plant_variants: d/Kf, m/Kf, F_c/Kf [A], v_s [m/s], i_max [A]
THETA = (0.2, 0.06, 3.583 / 15.0)
VS = 1e-3
PHI = 10.0
NOISE_FREE = {'noise_std': 0.0, 'encoder_resolution': 0.0}


@functools.lru_cache(maxsize=None)
def friction_config():
    return config_for(variant('friction_5pct'), {'plant_simulator': {'ros__parameters':
                                                                     NOISE_FREE}})


@functools.lru_cache(maxsize=None)
def task_r():
    return task_reference(friction_config().task, TS)


def _move(distance=0.008, acceleration=75.0):
    cfg = friction_config()
    from wirebonder_ff.studies import single_move
    return task_reference(single_move(cfg.task, distance, acceleration), TS)


# ------------------------------------------------------------------- the inverse itself

def test_the_model_driven_by_the_inverse_is_at_the_reference_at_every_sample():
    # Dense oracle: the friction ODE integrated by solve_ivp (rtol 1e-12) under the ZOH x.
    r = _move()
    x = simulated_inverse(r, TS, THETA, VAC, VS)
    theta_v, theta_m, theta_c = THETA

    def rhs(_t, z, xk):
        return [z[1], (xk - theta_v * z[1] - theta_c * math.tanh(z[1] / VS)) / theta_m]

    z = [r[0], 0.0]
    worst = 0.0
    for k in range(r.size - 1):
        sol = solve_ivp(rhs, (0.0, TS), z, args=(x[k],), rtol=1e-12, atol=1e-15,
                        method='DOP853')
        z = sol.y[:, -1]
        worst = max(worst, abs(z[0] - r[k + 1]))
    # RK4 with sub-steps of 0.1 / stiffness: 9e-11 m measured, 0.004 x the noise floor
    assert worst < 3e-10
    # and at rest after the move the input is back at zero
    assert np.all(np.abs(x[-5:]) < 1e-9)


def test_without_friction_the_inverse_is_the_exact_zoh_deadbeat():
    # Closed form: the ZOH discretisation of 1 / (theta_m s^2 + theta_v s) driven by x
    # puts the position on r at every sample.
    r = _move(0.012, 45.0)
    theta = (0.2, 0.06, 0.0)
    x = simulated_inverse(r, TS, theta, VAC, VS)
    sys_d = cont2discrete((np.array([[0.0, 1.0], [0.0, -theta[0] / theta[1]]]),
                           np.array([[0.0], [1.0 / theta[1]]]), np.array([[1.0, 0.0]]),
                           np.array([[0.0]])), TS, 'zoh')
    _, y, _ = dlsim(sys_d[:4] + (TS,), x, x0=[r[0], 0.0])
    assert_allclose(y[1:, 0], r[1:], atol=1e-13 * np.ptp(r))
    # the velocity and acceleration gains without coulomb row: the same input
    assert_allclose(simulated_inverse(r, TS, theta[:2], VAC[:2], VS), x, atol=1e-12)
    # ZOH double integrator: the zero at -1 makes the deadbeat input alternate after a
    # move start; it is the same sequence the bases' rows smooth over
    assert np.max(np.abs(np.diff(x, 2))) > 0.1


def test_the_closed_forms_of_the_integration_agree_with_the_sub_stepped_rk4(monkeypatch):
    r = _move()
    fast = simulated_inverse(r, TS, THETA, VAC, VS)
    monkeypatch.setattr(si, 'SATURATED', 1e300)   # no saturated closed form
    monkeypatch.setattr(si, 'NEAR_REST', 0.0)     # no near-rest closed form
    slow = simulated_inverse(r, TS, THETA, VAC, VS)
    assert_allclose(fast, slow, atol=2e-8 * np.max(np.abs(slow)))


def test_the_jacobian_matches_central_differences():
    r = _move(0.006, 30.0)
    x, jac = inverse_jacobian(r, TS, THETA, VAC, VS)
    assert jac.shape == (3, r.size)
    for i in range(3):
        step = 1e-4 * THETA[i]
        up, down = np.array(THETA), np.array(THETA)
        up[i] += step
        down[i] -= step
        central = (simulated_inverse(r, TS, up, VAC, VS) -
                   simulated_inverse(r, TS, down, VAC, VS)) / (2 * step)
        assert_allclose(jac[i], central, atol=1e-4 * np.max(np.abs(central)))


@pytest.mark.parametrize('bases, theta, match', [
    (('velocity', 'jerk'), (0.1, 0.1), 'feedforward.bases'),
    (('velocity', 'coulomb'), (0.1, 0.1), 'acceleration'),
    (VAC, (0.2, 0.0, 0.1), 'must be > 0'),
    (VAC, (0.2, 0.06, -0.1), 'must be >= 0'),
    (VAC, (0.2, 0.06), 'one per basis'),
    (VAC + ('jerk',), (0.2, 0.06, 0.1, -1e-6), 'jerk gain'),
    (VAC + ('snap',), (0.2, 0.06, 0.1, -1e-9), 'snap gain'),
    (VAC, (0.2, math.nan, 0.1), 'finite'),
])
def test_bad_models_are_refused(bases, theta, match):
    with pytest.raises(ValueError, match=match):
        simulated_inverse(_move(), TS, theta, bases, VS)


def test_bad_signals_are_refused():
    with pytest.raises(ValueError, match='reference'):
        simulated_inverse(np.array([0.0, math.nan, 0.0]), TS, THETA, VAC, VS)
    with pytest.raises(ValueError, match='sample_time'):
        simulated_inverse(_move(), 0.0, THETA, VAC, VS)
    with pytest.raises(ValueError, match='coulomb_velocity'):
        simulated_inverse(_move(), TS, THETA, VAC, 0.0)


# ------------------------------------------------------------------ the closed loop

def _closed_loop(r=None):
    cfg = friction_config()
    backend = SimulationBackend(cfg)
    r = backend.reference if r is None else r
    return backend, ClosedLoopModel(r, TS, backend.gains, backend.delay_samples, 0,
                                    cfg.plant.motor_constant, cfg['controller']['u_max'])


def test_the_closed_loop_model_is_the_simulated_trial_bit_for_bit():
    # Oracle: the offline node set (plant simulator and controller) on the same plant.
    backend, model = _closed_loop()
    p = friction_config().plant
    rng = np.random.default_rng(3)
    _, f0, _, _ = friction_data()
    f = f0 + 0.01 * rng.standard_normal(f0.size)  # near the inverse, so that it tracks
    rec = backend.run(FeedforwardSpec('ilc', signal=tuple(f)))
    assert not rec.meta.get('aborted') and rec.e.size == f.size
    kf = p.motor_constant
    e = model.error(f, (p.damping / kf, p.mass / kf, p.friction_coulomb / kf), VAC,
                    p.friction_smoothing_velocity, p.i_max)
    assert np.array_equal(e, rec.e)


def test_the_closed_loop_model_validates_its_fields():
    backend, _ = _closed_loop()
    for kwargs, match in (({'reference': [0.0]}, 'reference'),
                          ({'sample_time': -1.0}, 'sample_time'),
                          ({'loop_delay': 1.5}, 'loop_delay'),
                          ({'motor_constant': 0.0}, 'motor_constant'),
                          ({'u_max': 0.0}, 'u_max')):
        args = {'reference': backend.reference, 'sample_time': TS, 'gains': backend.gains,
                **kwargs}
        with pytest.raises(ValueError, match=match):
            ClosedLoopModel(**args)
    _, model = _closed_loop()
    with pytest.raises(ValueError, match='as long'):
        model.error(np.zeros(3), THETA, VAC, VS, PHI)


# ---------------------------------------------------------------------- the fit

@functools.lru_cache(maxsize=None)
def friction_data():
    """Return the f that tracks the friction plant (its truth's inverse), as the learner."""
    cfg = friction_config()
    backend, model = _closed_loop()
    d = backend.delay_samples
    sp = ProcessSensitivity.from_models(cfg.nominal_model, backend.gains, d)
    r_fit = preview(backend.reference, d)
    x = simulated_inverse(r_fit, TS, THETA, VAC, VS)
    f = PHI * np.arctanh(x / PHI)
    return sp, f, r_fit, model


def test_the_output_error_fit_recovers_the_plant():
    sp, f, r_fit, model = friction_data()
    fit = fit_model(sp, f, r_fit, CANDIDATES['inverse'], closed_loop=model)
    assert_allclose(fit.theta, THETA, rtol=2e-4)
    assert fit.theta[1] == pytest.approx(THETA[1], rel=1e-5)
    assert fit.nonlinearity.parameters()['phi'] == pytest.approx(PHI, rel=1e-4)
    assert fit.coulomb_velocity == pytest.approx(VS, rel=1e-2)
    assert set(fit.std) == {'theta', 'coulomb_velocity', 'phi'}
    # its predicted error is the closed loop's error of f: tiny at the optimum
    e = predicted_error(fit, sp, f, r_fit, model)
    assert np.sqrt(np.mean(e ** 2)) < 1e-9
    # the coulomb rows on the same data leave far more (the friction within a sample)
    rows = fit_model(sp, f, r_fit, CANDIDATES['coulomb'])
    e_rows = predicted_error(rows, sp, f, r_fit, model)
    assert np.sqrt(np.mean(e_rows ** 2)) > 10 * np.sqrt(np.mean(e ** 2))
    with pytest.raises(ValueError, match='closed-loop model'):
        fit_model(sp, f, r_fit, CANDIDATES['inverse'])


def test_the_choice_takes_the_inverse_on_friction_and_round_trips():
    sp, f, r_fit, model = friction_data()
    choice = choose_model(sp, f, r_fit, ('paper', 'coulomb', 'inverse'), closed_loop=model)
    assert choice.best == 'inverse'
    fit = choice.best_fit
    assert fit.cv['significant'] and fit.cv['relative'] < choice.fits['coulomb'].cv['relative']
    entry = fit.as_dict()
    assert entry['inverse'] == 'simulated'
    back = ModelFit.from_dict('inverse', entry)
    assert back.spec == fit.spec
    f1, _ = fit.feedforward(r_fit, TS)
    f2, _ = back.feedforward(r_fit, TS)
    assert np.array_equal(f1, f2)
    # the controller runs the same feedforward from its parameters
    spec = model_spec(fit)
    assert spec.inverse == 'simulated'
    assert controller_parameters(spec)['feedforward.inverse'] == 'simulated'
    f3, _ = compute_feedforward(spec, model.reference, TS, model.loop_delay)
    assert np.array_equal(f3, f1)


def test_without_friction_in_the_chosen_rows_the_inverse_is_not_fitted():
    sp, _, r_fit, model = friction_data()
    theta = (0.2, 0.06)
    f, _ = compute_feedforward(FeedforwardSpec('wiener', theta=theta, phi=9.0), r_fit, TS)
    choice = choose_model(sp, f, r_fit, ('paper', 'coulomb', 'inverse'), closed_loop=model)
    assert choice.best == 'paper' and 'inverse' not in choice.fits
    assert 'not fitted' in choice.criterion


def test_the_specs_and_parameters_of_a_simulated_inverse_are_checked():
    assert parse_candidate('velocity+acceleration+coulomb:atanh:simulated').simulated
    for bad in ('velocity+jerk+ripple_sin:atanh:simulated',
                'velocity+acceleration:monotone:simulated',
                'velocity+acceleration:atanh:exact'):
        with pytest.raises(ValueError):
            parse_candidate(bad)
    with pytest.raises(ValueError, match='feedforward.inverse'):
        FeedforwardSpec('wiener', theta=THETA, bases=VAC, inverse='exact')
    with pytest.raises(ValueError, match='monotone'):
        FeedforwardSpec('wiener', theta=THETA, bases=VAC, nonlinearity='monotone',
                        inverse='simulated')
    with pytest.raises(ValueError, match='acceleration'):
        FeedforwardSpec('wiener', theta=(0.1,), bases=('velocity',), inverse='simulated')
    # mode linear runs x itself
    spec = FeedforwardSpec('linear', theta=THETA, bases=VAC, inverse='simulated',
                           coulomb_velocity=VS)
    f, clipped = compute_feedforward(spec, task_r(), TS, 2)
    assert clipped == 0
    assert np.array_equal(f, simulated_inverse(preview(task_r(), 2), TS, THETA, VAC, VS))


# ------------------------------------------------------------------------- ILC-BF

def test_ilc_bf_of_the_inverse_corrects_a_mass_error_on_the_friction_plant():
    # Real trials of the offline node set; the model starts 1 % heavy.
    cfg = friction_config()
    backend = SimulationBackend(cfg)
    r = _move(0.012, 45.0)
    from wirebonder_ff.studies import single_move
    backend.set_task(single_move(cfg.task, 0.012, 45.0))
    d = backend.delay_samples
    sp = ProcessSensitivity.from_models(cfg.nominal_model, backend.gains, d)
    theta0 = np.array(THETA) * (1.0, 1.01, 1.0)

    def runner(theta):
        spec = FeedforwardSpec('wiener', theta=tuple(theta), phi=PHI, bases=VAC,
                               coulomb_velocity=VS, inverse='simulated')
        return backend.run(spec)

    with pytest.raises(ValueError, match='theta0'):
        BasisIlc(sp, preview(r, d), bases=VAC, inverse='simulated')
    result = run_ilc_bf(runner, sp, preview(r, d), theta0, 7, phi=PHI, bases=VAC,
                        coulomb_velocity=VS, inverse='simulated')
    # measured: 6.6e-6, 3.9e-6, 9.2e-7, 1.7e-7, 1.0e-7, 1.7e-8, 3.4e-9 m
    assert result.rms_error[-1] < 2e-3 * result.rms_error[0]
    assert result.theta[1] == pytest.approx(THETA[1], rel=1e-4)


def test_a_model_that_does_not_explain_the_trial_is_not_admissible():
    # The measured error of the f_NOILC trial carries 1 um the model cannot produce (a
    # ripple, say): its misfit is far beyond ADEQUACY x the NOILC rms, so the rows win.
    sp, f, r_fit, model = friction_data()
    k = np.arange(r_fit.size)
    unexplained = 1e-6 * np.sin(2 * np.pi * k / 97.0)
    odd = ClosedLoopModel(model.reference, TS, model.gains, model.loop_delay, 0,
                          model.motor_constant, model.u_max, measured=unexplained)
    choice = choose_model(sp, f, r_fit, ('paper', 'coulomb', 'inverse'), closed_loop=odd,
                          noise_rms=2e-8)
    cv = choice.fits['inverse'].cv
    assert cv['adequate'] is False and cv['fold_costs'] == []
    assert cv['misfit_rms'] > ADEQUACY * 2e-8
    assert choice.best == 'coulomb'
    # the same data with the trial's error as measured (none): admissible and chosen
    good = choose_model(sp, f, r_fit, ('paper', 'coulomb', 'inverse'), closed_loop=model,
                        noise_rms=2e-8)
    assert good.fits['inverse'].cv['adequate'] and good.best == 'inverse'


# ----------------------------------------------------- output dynamics: a lag, a mode

def test_the_prefiltered_reference_is_r_plus_c1_r_dot_plus_c2_r_ddot():
    # Closed form: for the cubic r = t^2 + t^3 the central differences give
    # r' = 2 t + 3 t^2 + Ts^2 and r'' = 2 + 6 t exactly (interior samples).
    t = np.arange(50) * TS
    r = t ** 2 + t ** 3
    c1, c2 = 8e-5, 1e-7
    out = si.prefiltered_reference(r, TS, c1, c2)
    expected = r + c1 * (2 * t + 3 * t ** 2 + TS ** 2) + c2 * (2 + 6 * t)
    assert_allclose(out[1:-1], expected[1:-1], rtol=1e-12, atol=1e-18)
    assert np.array_equal(si.prefiltered_reference(r, TS, 0.0, 0.0), r)
    theta = (0.2, 0.06, 0.1, 0.06 * c1, 0.06 * c2)
    assert si.output_dynamics(VAC + ('jerk', 'snap'), theta) == \
        pytest.approx((c1, c2), rel=1e-12)
    assert si.output_dynamics(VAC, THETA) == (0.0, 0.0)


def _model_error(bases, theta, plant_theta, plant_bases, period=0.02):
    """Rms error of the model plant of (plant_theta, plant_bases) under the inverse of theta."""
    _, _, r_fit, model = friction_data()
    x = simulated_inverse(r_fit, TS, theta, bases, VS, period)
    f = PHI * np.arctanh(x / PHI)
    e = model.error(f, plant_theta, plant_bases, VS, PHI, ripple_period=period)
    return float(np.sqrt(np.mean(e ** 2)))


@pytest.mark.parametrize('c1, c2', [(1.0 / (2 * np.pi * 2000.0), 0.0),
                                    (2 * 0.03 / (2 * np.pi * 550.0),
                                     1.0 / (2 * np.pi * 550.0) ** 2)])
def test_the_inverse_with_output_dynamics_tracks_the_model_with_the_lag_or_mode(c1, c2):
    # Dense oracle: the core's Hammerstein plant with the current loop (c2 = 0) or the
    # flexible mode, friction 5 %, in the trial's closed loop. Measured: a 2 kHz lag 7.6e-8
    # vs 7.6e-6 m with the rigid inverse, a 550 Hz mode 3.8e-8 vs 5.1e-6 m.
    bases = VAC + (('jerk',) if c2 == 0.0 else ('jerk', 'snap'))
    theta = THETA + ((THETA[1] * c1,) if c2 == 0.0 else (THETA[1] * c1, THETA[1] * c2))
    _, model = _closed_loop()
    p = model.plant_parameters(theta, bases, VS, PHI)
    if c2 == 0.0:
        assert p.current_loop_bandwidth_hz == pytest.approx(2000.0, rel=1e-12)
        assert p.flex_frequency_hz == 0.0
    else:
        assert p.flex_frequency_hz == pytest.approx(550.0, rel=1e-12)
        assert p.flex_damping == pytest.approx(0.03, rel=1e-12)
    with_dynamics = _model_error(bases, theta, theta, bases)
    rigid = _model_error(VAC, THETA, theta, bases)
    assert with_dynamics < 0.03 * rigid
    assert with_dynamics < 1e-7


def test_the_output_error_fit_recovers_a_current_loop_lag():
    # Data of the model class: the plant with friction 5 % and a 2 kHz current loop driven
    # by its inverse; the fit starts from the coulomb + jerk rows.
    c1 = 1.0 / (2 * np.pi * 2000.0)
    bases = VAC + ('jerk',)
    theta = THETA + (THETA[1] * c1,)
    sp, _, r_fit, model = friction_data()
    x = simulated_inverse(r_fit, TS, theta, bases, VS)
    f = PHI * np.arctanh(x / PHI)
    measured = model.error(f, theta, bases, VS, PHI)
    data = ClosedLoopModel(model.reference, TS, model.gains, model.loop_delay, 0,
                           model.motor_constant, model.u_max, measured=measured)
    fit = fit_model(sp, f, r_fit, CANDIDATES['inverse_lag'], closed_loop=data)
    assert fit.theta[1] == pytest.approx(THETA[1], rel=1e-4)
    assert si.output_dynamics(bases, fit.theta)[0] == pytest.approx(c1, rel=2e-2)
    assert fit.nonlinearity.parameters()['phi'] == pytest.approx(PHI, rel=1e-3)


def test_a_model_plant_the_core_cannot_integrate_does_not_end_the_fit():
    # Beyond 0.999 x the true friction the model plant refuses (as the core plant does a
    # friction too stiff for its sub-steps); the fit steps back and still finds the plant
    # near that edge. Measured: 10 of 70 evaluations refused, m/Kf -3.8e-5 off.
    sp, f, r_fit, model = friction_data()

    class Refusing(ClosedLoopModel):

        def misfit(self, feedforward, theta, bases, coulomb_velocity, phi, nonlinearity,
                   ripple_period, current_lag):
            calls.append(theta[2] > 0.999 * THETA[2])
            if calls[-1]:
                raise ValueError('friction_smoothing_velocity is too small')
            return super().misfit(feedforward, theta, bases, coulomb_velocity, phi,
                                  nonlinearity, ripple_period, current_lag)

    calls = []
    refusing = Refusing(model.reference, TS, model.gains, model.loop_delay, 0,
                        model.motor_constant, model.u_max)
    fit = fit_model(sp, f, r_fit, CANDIDATES['inverse'], closed_loop=refusing)
    assert any(calls)
    assert fit.theta[2] <= 0.999 * THETA[2]
    assert fit.theta[1] == pytest.approx(THETA[1], rel=5e-4)


# ------------------------------------------------------------------ a force ripple

RIPPLE = ('ripple_sin', 'ripple_cos')


def test_the_ripple_divides_the_current_by_the_relative_force_constant():
    # Closed form: x / (1 + c_s sin(2 pi rbar / P) + c_c cos(2 pi rbar / P)), rbar the
    # interval's midpoint of the reference (the last sample holds it).
    r = _move() + 0.003
    c = (0.02, -0.015)
    plain = simulated_inverse(r, TS, THETA, VAC, VS)
    rippled = simulated_inverse(r, TS, THETA + c, VAC + RIPPLE, VS, 0.025)
    mid = np.append((r[1:] + r[:-1]) / 2.0, r[-1])
    k = 2 * np.pi / 0.025
    assert_allclose(rippled, plain / (1 + c[0] * np.sin(k * mid) + c[1] * np.cos(k * mid)),
                    rtol=1e-12)
    assert si.ripple_modulation(r, VAC, THETA) is None
    with pytest.raises(ValueError, match='ripple amplitude'):
        simulated_inverse(r, TS, THETA + (0.8, 0.8), VAC + RIPPLE, VS)
    with pytest.raises(ValueError, match='ripple_period'):
        simulated_inverse(r, TS, THETA + c, VAC + RIPPLE, VS, 0.0)


def test_the_inverse_with_a_ripple_tracks_the_model_plant_with_that_ripple():
    # Dense oracle: the core plant with Kf (1 + a sin(2 pi p / P + phase)), a = 3 %, the
    # phase from the gains and the reference's start, friction 5 %. Measured: 1.6e-8 m
    # against 8.4e-6 m for the inverse without the ripple.
    c = (0.03 * math.cos(0.7), 0.03 * math.sin(0.7))
    _, model = _closed_loop()
    p = model.plant_parameters(THETA + c, VAC + RIPPLE, VS, PHI, ripple_period=0.02)
    assert p.ripple_amplitude == pytest.approx(0.03, rel=1e-12)
    assert p.ripple_period == 0.02
    assert p.ripple_phase == pytest.approx(0.7 + 2 * np.pi * model.reference[0] / 0.02,
                                           rel=1e-12)
    with_ripple = _model_error(VAC + RIPPLE, THETA + c, THETA + c, VAC + RIPPLE)
    without = _model_error(VAC, THETA, THETA + c, VAC + RIPPLE)
    assert with_ripple < 0.03 * without
    assert with_ripple < 1e-7


def test_the_output_error_fit_recovers_a_ripple_and_the_controller_runs_it():
    # Data of the model class: friction 5 % and a 3 % ripple over 20 mm at phase 0.7 rad,
    # driven by its inverse; the fit starts from the coulomb + ripple rows (their period
    # 0.2 % long over the 10 mm travel). Measured: amplitude and period to 1e-12.
    c = (0.03 * math.cos(0.7), 0.03 * math.sin(0.7))
    bases = VAC + RIPPLE
    theta = THETA + c
    sp, _, r_fit, model = friction_data()
    x = simulated_inverse(r_fit, TS, theta, bases, VS, 0.02)
    f = PHI * np.arctanh(x / PHI)
    measured = model.error(f, theta, bases, VS, PHI, ripple_period=0.02)
    data = ClosedLoopModel(model.reference, TS, model.gains, model.loop_delay, 0,
                           model.motor_constant, model.u_max, measured=measured)
    fit = fit_model(sp, f, r_fit, CANDIDATES['inverse_ripple'], closed_loop=data)
    assert fit.theta[1] == pytest.approx(THETA[1], rel=1e-4)
    assert math.hypot(*fit.theta[3:]) == pytest.approx(0.03, rel=1e-6)
    assert math.atan2(fit.theta[4], fit.theta[3]) == pytest.approx(0.7, rel=1e-6)
    assert fit.ripple_period == pytest.approx(0.02, rel=1e-6)
    assert 'ripple_period' in fit.std
    # the controller's feedforward from the model's parameters is the fit's own
    f_fit, _ = fit.feedforward(r_fit, TS)
    f_ctrl, _ = compute_feedforward(model_spec(fit), model.reference, TS, model.loop_delay)
    assert np.array_equal(f_ctrl, f_fit)


def test_a_simulated_model_is_not_fitted_when_one_of_fewer_bases_explains_the_trial():
    # Friction 5 % noise-free: `inverse` explains the trial to the noise, so `inverse_lag`
    # (its bases and jerk, jerk significant among the rows) is not fitted; without a noise
    # estimate nothing counts as explained and it is.
    sp, f, r_fit, model = friction_data()
    names = ('paper', 'coulomb', 'jerk', 'inverse', 'inverse_lag')
    pruned = choose_model(sp, f, r_fit, names, closed_loop=model, noise_rms=2e-8)
    assert pruned.fits['jerk'].cv['significant']
    assert pruned.fits['inverse'].cv['adequate'] and 'inverse_lag' not in pruned.fits
    assert 'explains the trial to the noise): inverse_lag' in pruned.criterion
    full = choose_model(sp, f, r_fit, names, closed_loop=model)
    assert 'inverse_lag' in full.fits and full.best == pruned.best == 'inverse'
