"""Servo controller and closed-loop trials: limits, bad samples, abort, feedforward modes."""

from dataclasses import replace
import math

import numpy as np
from numpy.testing import assert_allclose
import pytest

from wirebonder_ff.core.bases import feedforward_basis, feedforward_operator
from wirebonder_ff.core.config import config_from_dict
from wirebonder_ff.core.feedback import DiscreteFeedback
from wirebonder_ff.core.feedforward import compute_feedforward, FeedforwardSpec
from wirebonder_ff.core.plant import HammersteinPlant
from wirebonder_ff.core.reference import task_reference, TaskSpec
from wirebonder_ff.core.sensitivity import ProcessSensitivity
from wirebonder_ff.core.servo import ServoController
from wirebonder_ff.core.trials import ClosedLoop, run_trial, TrialRecord

CONFIG = config_from_dict({})
TS = CONFIG.plant.sample_time
THETA = (0.2, 0.06)


def controller(u_max=12.0, error_limit=math.inf, ramp_samples=40):
    return ServoController(DiscreteFeedback.from_gains(CONFIG.gains, TS), u_max, error_limit,
                           ramp_samples)


def reference(accelerations=(50.0,)):
    task = TaskSpec(distances=(0.01,) * len(accelerations), accelerations=accelerations)
    return task_reference(task, TS)


def test_command_always_within_u_max():
    ctrl = controller(u_max=3.0)
    n = 400
    r = np.zeros(n)
    f = 20.0 * np.sin(np.arange(n) / 5.0)
    ctrl.begin_trial(r, f)
    rng = np.random.default_rng(0)
    commands = [ctrl.step(float(y)) for y in 1e-3 * rng.standard_normal(n)]
    assert max(abs(u) for u in commands) <= 3.0
    rec = ctrl.take_record()
    assert np.max(np.abs(rec.u)) <= 3.0
    assert rec.meta['saturated'] == int(np.count_nonzero(np.abs(rec.u) == 3.0)) > 0
    # Between trials the hold loop is limited too.
    assert all(abs(ctrl.step(y)) <= 3.0 for y in (1.0, -1.0, 0.5))
    with pytest.raises(ValueError, match='u_max'):
        controller(u_max=math.inf)
    with pytest.raises(ValueError, match='error_limit'):
        controller(error_limit=0.0)


@pytest.mark.parametrize('bad', [math.nan, math.inf, -math.inf])
def test_non_finite_measurement_holds_the_last_command(bad):
    ctrl = controller()
    n = 50
    r = np.linspace(0.0, 1e-4, n)
    f = np.full(n, 0.1)
    ctrl.begin_trial(r, f)
    ys = 1e-5 * np.sin(np.arange(n))
    for k, y in enumerate(ys):
        if k in (10, 11, 30):
            held = ctrl.last_command
            state = ctrl.feedback.state
            assert ctrl.step(bad) == held
            assert ctrl.feedback.state == state  # the feedback is not advanced
        else:
            ctrl.step(float(y))
    rec = ctrl.take_record()
    assert rec.meta['rejected'] == 3 and ctrl.rejected_total == 3
    assert rec.signals.shape == (6, n)
    assert np.all(np.isfinite(rec.signals))
    assert rec.u[10] == rec.u[9] and rec.u[11] == rec.u[9]
    assert rec.y[10] == rec.y[9]                 # last good reading recorded
    assert rec.e[11] == pytest.approx(r[11] - rec.y[9])
    # Outside a trial a bad sample is counted and the command held as well.
    assert ctrl.step(bad) == ctrl.last_command
    assert ctrl.rejected_total == 4


def test_error_beyond_the_limit_aborts_and_ramps_to_zero():
    ramp = 20
    ctrl = controller(error_limit=1e-4, ramp_samples=ramp)
    n = 300
    r = np.concatenate([np.zeros(50), np.full(n - 50, 5e-4)])  # a step the limit refuses
    ctrl.begin_trial(r, np.zeros(n), meta={'trial_id': 7})
    commands = []
    while ctrl.active:
        assert ctrl.take_record() is None        # not before the ramp has ended
        commands.append(ctrl.step(0.0))
    rec = ctrl.take_record()
    assert rec is not None
    assert rec.meta['aborted'] is True
    assert rec.meta['samples_run'] == 51
    assert 'error_limit' in rec.meta['abort_reason']
    assert rec.meta['trial_id'] == 7
    assert rec.signals.shape == (6, 51)          # truncated at the aborting sample
    assert abs(rec.e[-1]) > 1e-4
    # After the abort the command ramps linearly from the last one to zero.
    u_abort = rec.u[-1]
    ramp_cmds = np.array(commands[51:])
    assert ramp_cmds.size == ramp
    assert_allclose(ramp_cmds, u_abort * np.arange(ramp - 1, -1, -1) / ramp, rtol=1e-12)
    assert ramp_cmds[-1] == 0.0
    assert ctrl.take_record() is None            # handed over once


def test_begin_trial_while_active_raises():
    ctrl = controller()
    ctrl.begin_trial(np.zeros(10), np.zeros(10))
    ctrl.step(0.0)
    with pytest.raises(RuntimeError, match='already running'):
        ctrl.begin_trial(np.zeros(10), np.zeros(10))
    for _ in range(9):
        ctrl.step(0.0)
    assert not ctrl.active
    ctrl.begin_trial(np.zeros(5), np.zeros(5))    # allowed again


@pytest.mark.parametrize('r,f', [
    (np.zeros(5), np.zeros(6)), (np.zeros((2, 3)), np.zeros((2, 3))), (np.zeros(0), np.zeros(0)),
    (np.array([0.0, np.nan]), np.zeros(2)), (np.zeros(2), np.array([np.inf, 0.0])),
])
def test_begin_trial_refuses_bad_signals(r, f):
    with pytest.raises(ValueError):
        controller().begin_trial(r, f)


def linear_loop(noise=0.0):
    params = replace(CONFIG.plant, i_max=math.inf, noise_std=noise, encoder_resolution=0.0)
    return params, ClosedLoop(HammersteinPlant(params), controller(), TS)


def test_closed_loop_is_the_linear_model_e_equals_s_r_minus_sp_f():
    """With the exact linear plant: e = S r - SP f (paper eq. 2), by superposition."""
    params, _ = linear_loop()
    sp = ProcessSensitivity.from_models(params, CONFIG.gains)
    r = reference((30.0, 80.0))
    f = feedforward_operator(THETA, feedforward_basis(r, TS)) * 0.7
    e_r = linear_loop()[1].run(r, FeedforwardSpec('none')).e
    e_f = linear_loop()[1].run(np.zeros_like(r), FeedforwardSpec('ilc', signal=tuple(f))).e
    e_rf = linear_loop()[1].run(r, FeedforwardSpec('ilc', signal=tuple(f))).e
    assert_allclose(e_f, -sp.apply(f), rtol=0, atol=1e-9 * np.max(np.abs(e_f)))
    assert_allclose(e_rf, e_r + e_f, rtol=0, atol=1e-9 * np.max(np.abs(e_r)))


def test_closed_loop_feedforward_modes():
    r = reference((80.0,))
    basis = feedforward_basis(r, TS)
    loop = ClosedLoop(HammersteinPlant(CONFIG.plant), controller(), TS)
    none = loop.run(r, FeedforwardSpec('none'))
    assert np.all(none.f == 0.0) and none.meta['feedforward'] == 'none'
    lin = loop.run(r, FeedforwardSpec('linear', theta=THETA))
    assert_allclose(lin.f, feedforward_operator(THETA, basis))
    wie = loop.run(r, FeedforwardSpec('wiener', theta=THETA, phi=10.0))
    assert_allclose(wie.f, 10.0 * np.arctanh(feedforward_operator(THETA, basis) / 10.0))
    assert wie.meta['clipped'] == 0
    clipped = loop.run(r, FeedforwardSpec('wiener', theta=THETA, phi=3.0))
    assert clipped.meta['clipped'] > 0 and np.all(np.isfinite(clipped.f))
    signal = np.asarray(wie.f) * 0.5
    ilc = loop.run(r, FeedforwardSpec('ilc', signal=tuple(signal)))
    assert_allclose(ilc.f, signal)
    assert [rec.meta['trial_id'] for rec in (none, lin, wie, clipped, ilc)] == [1, 2, 3, 4, 5]
    assert loop.trials == 5
    # The Wiener feedforward compensates the saturation: much smaller error.
    assert wie.rms_error < 0.2 * lin.rms_error < 0.2 * none.rms_error
    for rec in (none, lin, wie, ilc):
        assert rec.signals.shape == (6, r.size)
        assert_allclose(rec.e, rec.r - rec.y)


def test_same_seed_same_trial():
    r = reference()
    spec = FeedforwardSpec('linear', theta=THETA)
    a = ClosedLoop(HammersteinPlant(CONFIG.plant), controller(), TS).run(r, spec)
    b = ClosedLoop(HammersteinPlant(CONFIG.plant), controller(), TS).run(r, spec)
    c = ClosedLoop(HammersteinPlant(replace(CONFIG.plant, seed=2)), controller(), TS).run(r, spec)
    assert np.array_equal(a.signals, b.signals)
    assert not np.array_equal(a.signals, c.signals)


def test_run_trial_orders_read_command_advance():
    plant = HammersteinPlant(replace(CONFIG.plant, noise_std=0.0, encoder_resolution=0.0))
    ctrl = controller()
    r = reference()
    rec = run_trial(plant, ctrl, r, np.zeros_like(r))
    assert plant.sample == r.size               # one advance per sample
    assert rec.y[0] == 0.0 and rec.u[0] == pytest.approx(ctrl.feedback.b[0] * r[0])
    assert rec.meta['samples'] == r.size and not rec.meta['aborted']


def test_compute_feedforward_validation():
    r = reference()
    with pytest.raises(ValueError, match='samples'):
        compute_feedforward(FeedforwardSpec('ilc', signal=(0.0,) * (r.size - 1)), r, TS)
    bad = [0.0] * r.size
    bad[3] = math.nan
    with pytest.raises(ValueError, match='finite'):
        compute_feedforward(FeedforwardSpec('ilc', signal=tuple(bad)), r, TS)
    f, clipped = compute_feedforward(FeedforwardSpec('none'), r, TS)
    assert f.shape == r.shape and not f.any() and clipped == 0


@pytest.mark.parametrize('kwargs,match', [
    ({'mode': 'magic'}, 'feedforward.mode'),
    ({'mode': 'linear', 'theta': (1.0,)}, 'feedforward.theta'),
    ({'mode': 'linear', 'theta': (1.0, math.nan)}, 'feedforward.theta'),
    ({'mode': 'wiener', 'phi': 0.0}, 'feedforward.phi'),
    ({'mode': 'wiener', 'phi': math.inf}, 'feedforward.phi'),
])
def test_feedforward_spec_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        FeedforwardSpec(**kwargs)


def test_trial_record_rows():
    signals = np.arange(15.0).reshape(5, 3)
    rec = TrialRecord(signals=signals)
    assert_allclose(rec.r, signals[0]) and assert_allclose(rec.u, signals[4])
    assert rec.rms_error == pytest.approx(math.sqrt(np.mean(signals[2] ** 2)))
    assert_allclose(rec.u_applied, signals[4])  # a record of before u_applied
    six = TrialRecord(signals=np.arange(18.0).reshape(6, 3))
    assert_allclose(six.u_applied, six.signals[5])
    with pytest.raises(AttributeError):
        rec.z


def test_command_delay_applies_u_k_from_sample_k_plus_d():
    from wirebonder_ff.core.trials import CommandDelay
    u = np.arange(1.0, 9.0)
    for d in (0, 1, 3):
        line = CommandDelay(d)
        applied = [line.push(v) for v in u]
        assert applied == [0.0] * d + list(u[:u.size - d])
    with pytest.raises(ValueError, match='delay_samples'):
        CommandDelay(-1)


def test_realtime_refuses_no_loop_delay():
    from fixtures import small_config
    loop = {'mode': 'realtime', 'servo.delay_samples': 0}
    with pytest.raises(ValueError, match='cannot run in realtime'):
        small_config(dict(loop), dict(loop))
    with pytest.raises(ValueError, match='delay_samples of plant_simulator'):
        small_config({'servo.delay_samples': 2}, {'servo.delay_samples': 1})
