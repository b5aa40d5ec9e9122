"""
Robust NOILC: the per-frequency contraction factor and the robustness filter Q.

The factor ``conj(SPh) (SPh - SP) / (|SPh|^2 + wf)`` is checked against the dense
lifted NOILC iteration matrix; the filter designed from a measured FRF is shown
to keep NOILC convergent on a plant whose 400 Hz mode the nominal model lacks.
"""

from dataclasses import replace
import functools

from fixtures import small_config, TWO_MOVES
import numpy as np
import pytest
from wirebonder_ff.core.config import config_from_dict
from wirebonder_ff.core.excitation import design_excitation
from wirebonder_ff.core.feedback import DiscreteFeedback, pid_transfer_function
from wirebonder_ff.core.feedforward import FeedforwardSpec
from wirebonder_ff.core.frf import estimate_frf
from wirebonder_ff.core.noilc import NoilcSolver
from wirebonder_ff.core.nominal import NominalModel
from wirebonder_ff.core.plant import HammersteinPlant
from wirebonder_ff.core.robustness import design_robustness_filter, noilc_contraction
from wirebonder_ff.core.sensitivity import ProcessSensitivity
from wirebonder_ff.core.servo import ServoController
from wirebonder_ff.core.simulated_backend import SimulationBackend
from wirebonder_ff.core.trials import run_trial
from wirebonder_ff.oracles import lifted_sp

CONFIG = config_from_dict({})
TS = CONFIG.plant.sample_time
FLEX = {'flex_frequency_hz': 400.0, 'flex_damping': 0.02}


def test_contraction_factor_equals_the_lifted_iteration():
    n = 1600
    model = CONFIG.nominal_model
    truth = replace(model, mass=1.1 * model.mass, **FLEX)
    sph = ProcessSensitivity.from_models(model, CONFIG.gains)
    sp = ProcessSensitivity.from_models(truth, CONFIG.gains)
    g1, g2 = lifted_sp(sph, n), lifted_sp(sp, n)
    scale = np.max(np.abs(g1))
    g1, g2 = g1 / scale, g2 / scale
    wf = 1e-3 * (sph.gain_scale / scale) ** 2
    m = np.linalg.solve(g1.T @ g1 + wf * np.eye(n), g1.T @ g1 - g1.T @ g2)
    b, a = pid_transfer_function(CONFIG.gains, TS)
    k = np.arange(n)
    window = np.sin(np.pi * k / n) ** 4
    inner = slice(n // 2 - 200, n // 2 + 200)
    for f_hz in (50.0, 150.0, 395.0):
        x = window * np.cos(2 * np.pi * f_hz * k * TS)
        y = m @ x
        # Complex amplitude of both in the middle of the trial (lock-in).
        ref = np.exp(-2j * np.pi * f_hz * k[inner] * TS)
        ratio = np.sum(y[inner] * ref) / np.sum(x[inner] * ref)
        z = np.exp(2j * np.pi * f_hz * TS)
        ph = NominalModel.from_plant_parameters(model).frequency_response(f_hz)
        pt = NominalModel.from_plant_parameters(truth).frequency_response(f_hz)
        c = np.sum(b * z ** -np.arange(b.size)) / np.sum(a * z ** -np.arange(a.size))
        sph_f, spt_f = ph / (1 + ph * c) / scale, pt / (1 + pt * c) / scale
        expected = noilc_contraction(sph_f, spt_f, wf)
        assert abs(ratio - expected) <= 0.03 * abs(expected) + 2e-3, (f_hz, ratio, expected)


@functools.lru_cache(maxsize=None)
def measured_frf():
    plant = replace(CONFIG.plant, **FLEX)
    ex = design_excitation(TS, 10.0, 12.0)
    controller = ServoController(DiscreteFeedback.from_gains(CONFIG.gains, TS), 12.0, 2e-3)
    rec = run_trial(HammersteinPlant(plant), controller, ex.r, ex.f)
    return estimate_frf(ex.design, rec)


def test_filter_meets_the_margin_and_plain_noilc_does_not():
    est = measured_frf()
    nominal = NominalModel.from_plant_parameters(CONFIG.nominal_model)   # rigid: lacks the mode
    q = design_robustness_filter(est, nominal, CONFIG.gains, 1e-6, margin=0.1)
    assert q.margin_without_filter < 0.0            # plain NOILC: rho > 1 near 400 Hz
    assert q.margin >= 0.1
    assert q.cutoff_hz is not None and 100.0 < q.cutoff_hz < 400.0
    assert np.max(q.q_gain * q.rho_worst) == pytest.approx(1.0 - q.margin)
    assert q.required_wf_relative > 1e-6
    # A larger wf alone does it too.
    q_wf = design_robustness_filter(est, nominal, CONFIG.gains, 1.01 * q.required_wf_relative)
    assert q_wf.cutoff_hz is None and q_wf.margin >= 0.1 - 1e-9
    # With the mode in the model no filter is needed.
    with_mode = replace(nominal, flex_frequency_hz=(400.0,), flex_damping=(0.02,))
    q_id = design_robustness_filter(est, with_mode, CONFIG.gains, 1e-6)
    assert q_id.cutoff_hz is None and q_id.margin > 0.5
    # Zero phase and O(N): a low-frequency sine passes unchanged and in phase.
    t = np.arange(4000) * TS
    x = np.sin(2 * np.pi * 10.0 * t)
    assert np.max(np.abs(q.apply(x) - x)[500:-500]) < 1e-3


@pytest.mark.slow
def test_filtered_noilc_converges_where_plain_noilc_does_not():
    est = measured_frf()
    # The loop of the FRF and of SP_hat here: no delay (servo.delay_samples 0, lockstep).
    cfg = small_config({**TWO_MOVES, 'servo.delay_samples': 0},
                       {**FLEX, 'servo.delay_samples': 0})
    nominal = NominalModel.from_plant_parameters(cfg.nominal_model)
    q = design_robustness_filter(est, nominal, cfg.gains, 1e-6)
    sp = ProcessSensitivity.from_nominal(nominal, cfg.gains)
    backend = SimulationBackend(cfg)
    settle = backend.settle_samples
    solver = NoilcSolver(sp, 1e-6, end_samples=settle, ramp_samples=min(settle // 2, 40))

    def run(filtered, trials=10):
        backend = SimulationBackend(cfg)
        f, rms = None, []
        for _ in range(trials):
            spec = FeedforwardSpec('none') if f is None else FeedforwardSpec(
                'ilc', signal=tuple(f))
            rec = backend.run(spec)
            rms.append(rec.rms_error if not rec.meta['aborted'] else np.inf)
            if rec.meta['aborted']:
                break
            f = solver.update(rec.e, rec.f).f
            if filtered:
                f = q.apply(f)
        return rms

    plain, robust = run(False), run(True)
    # Plain NOILC: the error grows again (the 400 Hz content diverges).
    assert max(plain[3:]) > 2.0 * min(plain)
    # With Q: monotonic (up to the noise, 5 %) and far below the first trial.
    assert all(b <= 1.05 * a for a, b in zip(robust, robust[1:])), robust
    assert robust[-1] < 0.05 * robust[0]
