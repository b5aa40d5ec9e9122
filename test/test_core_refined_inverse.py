"""
A lag and a mode at once: their split, their output-error fit, the refined inverse.

Closed forms and oracles: :func:`split_dynamics` against the product of the lag and
the mode; the output-error fit of a simulated inverse with ``current_lag`` 0 on the
trial of a model plant with friction, a 2 kHz current loop and a 500 Hz mode gives
back the lag and the mode; :func:`refined_inverse` on that plant tracks the
*simulated stage* (the offline node set with the same plant, noise-free) far better
than the first-order inverse; on friction with a ripple it finds no descent and
returns its start unchanged (why ``refines`` leaves the ripple out).
"""

from dataclasses import replace
import functools
import math

import numpy as np
import pytest
from scipy.optimize import least_squares

from wirebonder_ff.core import feedforward_models
from wirebonder_ff.core.closed_loop_model import ClosedLoopModel, split_dynamics
from wirebonder_ff.core.config import feedforward_from
from wirebonder_ff.core.feedforward import compute_feedforward, FeedforwardSpec, preview
from wirebonder_ff.core.feedforward_models import (CANDIDATES, fit_model, LAG_GROUPS, ModelFit,
                                                   ModelSpec)
from wirebonder_ff.core.ilc_bf import BasisIlc, run_ilc_bf
from wirebonder_ff.core.model_specs import controller_parameters, model_spec
from wirebonder_ff.core.parameter_table import node_defaults
from wirebonder_ff.core.refined_inverse import (refine_feedforward, REFINE_ITERATIONS,
                                                refined_inverse, refines)
from wirebonder_ff.core.sensitivity import ProcessSensitivity
from wirebonder_ff.core.simulated_backend import SimulationBackend
from wirebonder_ff.core.simulated_inverse import (admissible_gains, check_inverse_bases,
                                                  RIPPLE_CAP, simulated_inverse)
from wirebonder_ff.plant_variants import config_for, variant
from wirebonder_ff.studies import single_move

TS = 5e-4
KF, MASS, DAMPING, FC, VS, PHI = 15.0, 0.9, 3.0, 2.15, 1e-3, 10.0
TAU = 1.0 / (2.0 * math.pi * 2000.0)           # 2 kHz current loop [s]
W, ZETA = 2.0 * math.pi * 500.0, 0.02           # 500 Hz mode
C1 = TAU + 2.0 * ZETA / W                       # (1 + tau s)(1 + 2 zeta / w s + s^2 / w^2)
C2 = 1.0 / W ** 2 + TAU * 2.0 * ZETA / W        # to second order
BASES = ('velocity', 'acceleration', 'coulomb', 'jerk', 'snap')
THETA = (DAMPING / KF, MASS / KF, FC / KF, MASS / KF * C1, MASS / KF * C2)
PLANT = {'mass': MASS, 'motor_constant': KF, 'damping': DAMPING, 'i_max': PHI,
         'friction.coulomb': FC, 'friction.smoothing_velocity': VS,
         'current_loop.bandwidth_hz': 2000.0, 'flex_frequency_hz': 500.0,
         'flex_damping': ZETA, 'noise_std': 0.0, 'encoder_resolution': 0.0}


@functools.lru_cache(maxsize=None)
def backend():
    """Return the simulated stage of the lag, the mode and friction 3 % (noise-free)."""
    return SimulationBackend(config_for(variant('default'),
                                        {'plant_simulator': {'ros__parameters': PLANT}}))


def _loop(r, measured=None):
    b = backend()
    return ClosedLoopModel(r, TS, b.gains, b.delay_samples, 0, KF,
                           b.config['controller']['u_max'], measured=measured)


def _spec(refine_iterations, lag=TAU):
    return FeedforwardSpec('wiener', theta=THETA, phi=PHI, bases=BASES, coulomb_velocity=VS,
                           inverse='simulated', current_lag=lag,
                           refine_iterations=refine_iterations)


# --------------------------------------------------------------------------- the split

def test_the_split_is_the_lag_times_the_mode_to_second_order():
    w, zeta = split_dynamics(C1, C2, TAU)
    assert w == pytest.approx(W, rel=1e-12) and zeta == pytest.approx(ZETA, rel=1e-12)
    params = _loop(backend().reference).plant_parameters(THETA, BASES, VS, PHI,
                                                         current_lag=TAU)
    assert params.current_loop_bandwidth_hz == pytest.approx(2000.0, rel=1e-12)
    assert params.flex_frequency_hz == pytest.approx(500.0, rel=1e-12)
    assert params.flex_damping == pytest.approx(ZETA, rel=1e-12)
    for c1, c2, lag in ((C1, C2, 1.01 * C1), (C1, 1e-12, 0.5 * C1), (C1, C2, 0.0)):
        with pytest.raises(ValueError, match='does not split'):
            split_dynamics(c1, c2, lag)


def test_a_current_lag_needs_a_simulated_inverse_with_jerk_and_snap():
    ModelSpec('ok', BASES, 'atanh', inverse='simulated', current_lag=0.0)
    for kwargs in ({'inverse': 'bases'}, {'bases': BASES[:4]}):
        with pytest.raises(ValueError, match='current_lag needs'):
            ModelSpec('bad', **{'bases': BASES, 'nonlinearity': 'atanh',
                                'inverse': 'simulated', 'current_lag': 0.0, **kwargs})
    with pytest.raises(ValueError, match='current_lag'):
        ModelSpec('bad', BASES, 'atanh', inverse='simulated', current_lag=-1.0)
    assert CANDIDATES['inverse_full'].current_lag == 0.0
    assert CANDIDATES['inverse_full'].n_parameters == \
        replace(CANDIDATES['inverse_full'], current_lag=None).n_parameters + 1
    with pytest.raises(ValueError, match='current_lag > 0 needs jerk and snap'):
        FeedforwardSpec('wiener', theta=THETA[:4], phi=PHI, bases=BASES[:4],
                        inverse='simulated', current_lag=TAU)
    for bad, match in (({'current_lag': -1e-5}, 'current_lag'),
                       ({'refine_iterations': 51}, 'refine_iterations'),
                       ({'refine_iterations': 1.5}, 'refine_iterations')):
        with pytest.raises(ValueError, match=match):
            replace(_spec(0), **bad)


# ----------------------------------------------------------------------------- the fit

def test_the_output_error_fit_recovers_a_lag_and_a_mode_at_once(monkeypatch):
    # Data of the model class: the plant of the lag, the mode and friction driven by its
    # first-order inverse; the fit starts from the rows of the same bases and the best
    # share tau / c1 of each of LAG_GROUPS. Without the lag one mode of damping c1 w / 2 = 0.15
    # cannot be both: the fit leaves far more.
    b = backend()
    r_fit = preview(b.reference, b.delay_samples)
    sp = ProcessSensitivity.from_models(b.config.nominal_model, b.gains, b.delay_samples)
    f = PHI * np.arctanh(simulated_inverse(r_fit, TS, THETA, BASES, VS) / PHI)
    measured = _loop(b.reference).error(f, THETA, BASES, VS, PHI, current_lag=TAU)
    data = _loop(b.reference, measured)
    spec = ModelSpec('lag_flex', BASES, 'atanh', inverse='simulated', current_lag=0.0,
                     coulomb_velocity=VS)
    runs = []   # (lag share of the start, end cost) of every trust region

    def spy(fun, x0, **kwargs):
        end = least_squares(fun, x0, **kwargs)
        if len(x0) == len(BASES) + 2:   # theta, the lag share, log(phi); not the rows' fit
            runs.append((float(x0[-2]), float(end.cost)))
        return end
    monkeypatch.setattr(feedforward_models, 'least_squares', spy)
    fit = fit_model(sp, f, r_fit, spec, closed_loop=data)
    # One trust region from the best start of each group of shares; the lowest end is kept.
    assert len(runs) == len(LAG_GROUPS)
    assert all(share in group for (share, _), group in zip(runs, LAG_GROUPS))
    assert fit.current_lag == pytest.approx(TAU, rel=2e-2)
    # A fold of cross-validation starts from the whole fit's lag: one trust region.
    runs.clear()
    fold = fit_model(sp, f, r_fit, spec, closed_loop=data, start=fit)
    c1 = fit.theta[3] / fit.theta[1]
    assert len(runs) == 1 and runs[0][0] == pytest.approx(fit.current_lag / c1, rel=1e-9)
    assert fold.current_lag == pytest.approx(fit.current_lag, rel=1e-3)
    monkeypatch.undo()
    c1, c2 = fit.theta[3] / fit.theta[1], fit.theta[4] / fit.theta[1]
    w, zeta = split_dynamics(c1, c2, fit.current_lag)
    assert w == pytest.approx(W, rel=1e-2) and zeta == pytest.approx(ZETA, rel=0.15)
    assert fit.theta[1] == pytest.approx(THETA[1], rel=1e-4)
    assert 'current_lag' in fit.std
    entry = fit.as_dict()
    assert entry['current_lag'] == 0.0 and entry['fitted_current_lag'] == fit.current_lag
    back = ModelFit.from_dict('lag_flex', entry)
    assert back.spec == fit.spec and back.current_lag == fit.current_lag
    # The controller gets the lag and the refinement, and reads them back the same.
    ff = model_spec(fit)
    assert ff.current_lag == fit.current_lag and ff.refine_iterations == REFINE_ITERATIONS
    values = {**node_defaults('controller'), **controller_parameters(ff)}
    assert feedforward_from(values) == ff
    modal = fit_model(sp, f, r_fit, replace(spec, current_lag=None), closed_loop=data)
    assert modal.cost > 30 * fit.cost


# ------------------------------------------------------------------------- the inverse

def test_the_refined_inverse_tracks_the_stage_the_first_order_does_not():
    # Oracle: the offline node set on the true plant (not the model loop the refinement
    # runs on). The first-order inverse leaves 1.2e-7 m on the fastest move; refined,
    # the stage tracks to 1.2e-8 m (measured), and the model's own error falls.
    b = backend()
    task = single_move(b.config.task, 0.008, 75.0)
    b.set_task(task)
    first = b.run(_spec(0))
    refined = b.run(_spec(REFINE_ITERATIONS))
    assert refined.rms_error < 0.15 * first.rms_error
    assert first.rms_error > 2e-8  # the first order is visibly off on this plant
    model = {'theta': THETA, 'bases': BASES, 'coulomb_velocity': VS, 'phi': PHI,
             'nonlinearity': 'atanh', 'ripple_period': 0.02, 'current_lag': TAU}
    f, info = refined_inverse(first.f, b.reference, TS, model, b.gains, b.delay_samples,
                              u_max=b.config['controller']['u_max'],
                              iterations=REFINE_ITERATIONS)
    assert np.array_equal(f, refined.f)
    assert info.model_rms[-1] < 0.05 * info.model_rms[0]
    assert all(a > b for a, b in zip(info.model_rms, info.model_rms[1:]))  # descent
    assert len(info.model_rms) <= REFINE_ITERATIONS + 1
    f0, info0 = refined_inverse(first.f, b.reference, TS, model, b.gains,
                                b.delay_samples, iterations=0)
    assert np.array_equal(f0, first.f) and len(info0.model_rms) == 1
    b.set_task(b.config.task)


def test_friction_with_a_ripple_finds_no_descent_and_keeps_its_start():
    # Friction 5 % and a 3 % ripple, inverse of its own model: the stage stops a few 1e-8
    # m off at the end of moves and the friction at rest holds it there; the linearised
    # update moves nothing there, so no step (nor its halvings) lowers the model's error.
    b = SimulationBackend(config_for(variant('friction_5pct')))
    bases = ('velocity', 'acceleration', 'coulomb', 'ripple_sin', 'ripple_cos')
    theta = (0.2, 0.06, 3.583 / 15.0, 0.03 * math.cos(0.7), 0.03 * math.sin(0.7))
    spec = FeedforwardSpec('wiener', theta=theta, phi=PHI, bases=bases, coulomb_velocity=VS,
                           ripple_period=0.02, inverse='simulated', refine_iterations=4)
    assert not refines(bases) and refines(BASES) and refines(bases, TAU)
    f0, _ = compute_feedforward(replace(spec, refine_iterations=0), b.reference, TS,
                                b.delay_samples)
    f, info = refine_feedforward(spec, f0, b.reference, TS, b.gains, b.delay_samples)
    assert info.stopped == 'no descent' and np.array_equal(f, f0)
    assert info.model_rms[0] > 1e-8


def test_a_model_plant_the_feedback_does_not_stabilise_keeps_the_first_order():
    # A 3 ms lag (53 Hz) under the 60 Hz PID: the model loop is unstable, there is nothing
    # to learn on, and the start comes back (and the trial runs it) with the reason.
    b = backend()
    model = {'theta': THETA[:3] + (THETA[1] * 3e-3,), 'bases': BASES[:4],
             'coulomb_velocity': VS, 'phi': PHI, 'nonlinearity': 'atanh',
             'ripple_period': 0.02, 'current_lag': 0.0}
    f0 = np.linspace(0.0, 1.0, b.reference.size)
    f, info = refined_inverse(f0, b.reference, TS, model, b.gains, b.delay_samples,
                              iterations=4)
    assert np.array_equal(f, f0) and info.stopped.startswith('no model loop (')
    assert 'unstable' in info.stopped and len(info.model_rms) == 1


def test_the_refinement_is_validated():
    b = backend()
    model = {'theta': THETA, 'bases': BASES, 'coulomb_velocity': VS, 'phi': PHI,
             'nonlinearity': 'atanh', 'ripple_period': 0.02, 'current_lag': TAU}
    f = np.zeros(b.reference.size)
    for kwargs, match in (({'iterations': 51}, 'iterations'),
                          ({'iterations': -1}, 'iterations'),
                          ({'f0': np.zeros(3)}, 'as long'),
                          ({'f0': np.full(f.size, np.nan)}, 'finite')):
        args = {'f0': f, 'r': b.reference, 'sample_time': TS, 'model': model,
                'gains': b.gains, 'loop_delay': b.delay_samples, **kwargs}
        with pytest.raises(ValueError, match=match):
            refined_inverse(**args)
    # gains no model plant has (ILC-BF can get there): the start comes back, with why
    f_bad, info = refined_inverse(f, b.reference, TS, {**model, 'current_lag': 2 * C1},
                                  b.gains, b.delay_samples)
    assert np.array_equal(f_bad, f) and info.model_rms == []
    assert info.stopped.startswith('no model plant (') and 'does not split' in info.stopped
    with pytest.raises(ValueError, match='needs the feedback gains'):
        compute_feedforward(_spec(2), b.reference, TS, b.delay_samples)


def test_ilc_bf_keeps_the_gains_of_a_simulated_model_admissible(monkeypatch):
    # Closed form of the projection, and that what it returns is a valid inverse.
    bases = BASES + ('ripple_sin', 'ripple_cos')
    theta = np.array(THETA + (0.01, -0.02))
    assert np.array_equal(admissible_gains(bases, theta, 1e-4), theta)  # valid: unchanged
    bad = np.array([0.2, -0.05, -0.1, -1e-6, -1.4e-7, 0.8, 0.8])
    got = admissible_gains(bases, bad, 1e-4)
    assert got.tolist()[:5] == [0.2, 1e-4, 0.0, 0.0, 0.0]
    assert math.hypot(*got[5:]) == pytest.approx(RIPPLE_CAP, rel=1e-12)
    assert got[5] == pytest.approx(got[6], rel=1e-12)  # the phase kept
    check_inverse_bases(bases, got)
    # ILC-BF whose updates push the snap gain below 0 (as noise did in realtime): the
    # projection holds it at 0 and every trial runs (the controller would refuse it).
    b = SimulationBackend(config_for(variant('friction_5pct')))
    b.set_task(single_move(b.config.task, 0.004, 40.0))
    bases = ('velocity', 'acceleration', 'coulomb', 'snap')
    theta0 = (0.2, 0.06, 3.583 / 15.0, 0.0)
    sp = ProcessSensitivity.from_models(b.config.nominal_model, b.gains, b.delay_samples)
    seen = []

    def runner(theta):
        seen.append(list(theta))
        return b.run(FeedforwardSpec('wiener', theta=tuple(theta), phi=PHI, bases=bases,
                                     coulomb_velocity=VS, inverse='simulated'))

    def downhill(self, theta, error):
        return np.asarray(theta) - np.array([0.0, 0.0, 0.0, 1e-8])

    monkeypatch.setattr(BasisIlc, 'update', downhill)
    result = run_ilc_bf(runner, sp, preview(b.reference, b.delay_samples), theta0, 3,
                        phi=PHI, bases=bases, coulomb_velocity=VS, inverse='simulated')
    assert [t[3] for t in seen] == [0.0, 0.0, 0.0] and result.theta[3] == 0.0
    with pytest.raises(ValueError, match='snap gain'):
        runner(theta0[:3] + (-1e-8,))
