"""
Identification from excitation trials run by the core simulation (records only).

Plants varied around the default config: mass and motor constant +-30 %, one
flexible mode at 300-800 Hz with damping 0.01-0.05, noise at the default 20 nm.
The identifier sees only the records (r, y, e, f, u) and the configured Kf.
"""

import copy
from dataclasses import replace
import functools
import math
import time

import numpy as np
import pytest

from wirebonder_ff.core.config import config_from_dict, nominal_model_from
from wirebonder_ff.core.excitation import design_excitation
from wirebonder_ff.core.feedback import DiscreteFeedback
from wirebonder_ff.core.frf import estimate_frf, IdentificationError
from wirebonder_ff.core.identification import fit_nominal_model, identify
from wirebonder_ff.core.identify_run import (identify_settings, plan_excitations,
                                             run_identification)
from wirebonder_ff.core.nominal import NominalModel
from wirebonder_ff.core.parameter_table import node_defaults
from wirebonder_ff.core.plant import HammersteinPlant
from wirebonder_ff.core.plant_parameters import PlantParameters
from wirebonder_ff.core.sensitivity import ProcessSensitivity
from wirebonder_ff.core.servo import ServoController
from wirebonder_ff.core.trials import CommandDelay, run_trial, TrialRecord

CONFIG = config_from_dict({})
TS = CONFIG.plant.sample_time
KF_CONFIGURED = 14.6    # the learner's model.motor_constant (the truth is 15 x factor)

PLANTS = {
    'rigid': {},
    'flex_300_z0.01': {'flex_frequency_hz': 300.0, 'flex_damping': 0.01},
    'flex_800_z0.05': {'flex_frequency_hz': 800.0, 'flex_damping': 0.05},
    'heavy_weak_flex_400': {'mass': 0.9 * 1.3, 'motor_constant': 15.0 * 0.7,
                            'flex_frequency_hz': 400.0, 'flex_damping': 0.02},
    'light_strong_flex_600': {'mass': 0.9 * 0.7, 'motor_constant': 15.0 * 1.3,
                              'flex_frequency_hz': 600.0, 'flex_damping': 0.03},
}


def excitation_record(plant_kwargs, **design_kwargs):
    plant = PlantParameters(**plant_kwargs)
    ex = design_excitation(TS, 10.0, 12.0, **design_kwargs)
    controller = ServoController(DiscreteFeedback.from_gains(CONFIG.gains, TS), 12.0, 2e-3)
    return ex, run_trial(HammersteinPlant(plant), controller, ex.r, ex.f), plant


@functools.lru_cache(maxsize=None)
def identified(name):
    ex, rec, plant = excitation_record(PLANTS[name])
    return identify(ex.design, rec, KF_CONFIGURED), plant, rec


@pytest.mark.parametrize('name', list(PLANTS))
def test_identified_model_matches_the_truth(name):
    res, plant, rec = identified(name)
    assert not rec.meta['aborted']
    truth = plant.mass / plant.motor_constant
    assert res.mass_over_kf == pytest.approx(truth, rel=0.02)
    assert res.mass == pytest.approx(KF_CONFIGURED * res.mass_over_kf)
    if plant.flex_frequency_hz > 0.0:
        assert len(res.flex_modes) == 1, res.flex_modes
        f_hz, zeta = res.flex_modes[0]
        assert f_hz == pytest.approx(plant.flex_frequency_hz, rel=0.03)
        assert zeta == pytest.approx(plant.flex_damping, rel=0.3)
    else:
        assert res.flex_modes == []
    assert res.fit_error < 0.05
    d = res.as_dict()
    assert set(d) == {'mass_over_kf', 'damping_over_kf', 'flex_modes', 'current_loop_hz',
                      'fit_error', 'seconds', 'force_ripple'}
    assert d['force_ripple'] is None   # identify() has no loop: the FRF alone
    assert d['current_loop_hz'] == 0.0   # no current loop in these plants: none fitted
    assert 0.0 < d['seconds'] < 30.0


def test_frf_std_matches_the_error_against_the_truth():
    res, plant, _ = identified('flex_300_z0.01')
    truth = NominalModel.from_plant_parameters(plant).frequency_response(res.frequencies)
    z = np.abs(res.frf - truth) / res.frf_std
    # The variance from the period spread plus the distortion lines covers the
    # error: rms of the normalised error near 1, few lines beyond 4 std (a std
    # from 4 periods has 3 degrees of freedom per line: heavy tails, ~5 % seen).
    assert 0.3 < float(np.sqrt(np.mean(z ** 2))) < 2.0
    assert np.mean(z > 4.0) < 0.1
    assert np.mean(z > 10.0) < 0.01


def test_excitation_respects_the_limits():
    ex = design_excitation(TS, 10.0, 12.0, peak_fraction=0.1, velocity=0.03)
    d = ex.design
    assert np.max(np.abs(ex.f)) == pytest.approx(1.0, rel=1e-9)
    assert d.crest_factor < 2.0
    assert ex.r.shape == ex.f.shape == (d.samples,)
    v = np.diff(ex.r) / TS
    seg = slice(d.ramp_samples + 1, d.samples - d.ramp_samples - 1)
    assert np.allclose(v[seg], 0.03)
    assert v[0] == 0.0 and abs(v[-1]) < 1e-6
    assert set(d.lines).isdisjoint(d.detection_lines)
    assert all(b % 2 == 1 for b in d.lines)
    # A smaller u_max bounds the peak instead of i_max.
    assert np.max(np.abs(design_excitation(TS, 10.0, 4.0).f)) == pytest.approx(0.4)


def test_nominal_sensitivity_equals_the_plant_parameter_one():
    for flex in (0.0, 300.0):
        params = replace(CONFIG.nominal_model, flex_frequency_hz=flex, flex_damping=0.02)
        a = ProcessSensitivity.from_models(params, CONFIG.gains)
        b = ProcessSensitivity.from_nominal(NominalModel.from_plant_parameters(params),
                                            CONFIG.gains)
        x = np.random.default_rng(0).standard_normal(3000)
        assert np.max(np.abs(a.apply(x) - b.apply(x))) <= 1e-9 * np.max(np.abs(a.apply(x)))


def test_refuses_too_few_periods():
    ex, rec, _ = excitation_record({}, periods=3)
    with pytest.raises(IdentificationError, match='periods'):
        estimate_frf(ex.design, rec, min_periods=4)
    with pytest.raises(IdentificationError, match='samples'):
        estimate_frf(ex.design, rec.signals[:, :ex.design.samples // 2])


def test_refuses_non_finite_and_aborted_records():
    ex, rec, _ = excitation_record({}, periods=3)
    bad = rec.signals.copy()
    bad[1, ex.design.period_samples + 7] = math.nan
    bad[2, ex.design.period_samples + 7] = math.nan
    with pytest.raises(IdentificationError, match='non-finite'):
        estimate_frf(ex.design, bad)
    rec.meta['aborted'] = True
    with pytest.raises(IdentificationError, match='aborted'):
        estimate_frf(ex.design, rec)


def test_refuses_low_snr():
    ex, rec, _ = excitation_record({'noise_std': 2e-6}, periods=3, peak_fraction=0.005)
    with pytest.raises(IdentificationError, match='SNR'):
        identify(ex.design, rec, KF_CONFIGURED)


def test_refuses_a_mode_at_the_band_edge():
    ex, rec, _ = excitation_record({'flex_frequency_hz': 400.0, 'flex_damping': 0.02},
                                   band_hz=(5.0, 402.0))
    with pytest.raises(IdentificationError, match='edge'):
        identify(ex.design, rec, KF_CONFIGURED)


def test_refuses_a_model_form_that_does_not_fit():
    # Six sample delays in the drive (beyond the delays tried): a large misfit.
    ex, rec, _ = excitation_record({}, periods=3)
    sig = rec.signals.copy()
    sig[4:6] = np.roll(sig[4:6], -6, axis=1)  # u (and u applied) six samples ahead of y
    with pytest.raises(IdentificationError, match='misfit|SNR'):
        identify(ex.design, sig, KF_CONFIGURED)
    # Three are within the model form: identified as the input delay.
    sig[4:6] = np.roll(rec.signals[4:6], -3, axis=1)
    res = identify(ex.design, sig, KF_CONFIGURED)
    assert res.delay_samples == 3 and res.nominal_model().delay_samples == 3


def test_identification_time():
    ex, rec, _ = excitation_record(PLANTS['flex_300_z0.01'])
    t0 = time.perf_counter()
    est = estimate_frf(ex.design, rec)
    fit_nominal_model(est, KF_CONFIGURED)
    assert time.perf_counter() - t0 < 30.0


class LateBackend:
    """Excitation trials of the delay-1 loop where a seeded fraction of commands is late."""

    def __init__(self, plant_kwargs, late_fraction, seed=3):
        self.plant = HammersteinPlant(PlantParameters(**plant_kwargs))
        self.sample_time, self.gains, self.delay_samples, self.u_max = TS, CONFIG.gains, 1, 12.0
        self.servo = ServoController(DiscreteFeedback.from_gains(CONFIG.gains, TS), 12.0,
                                     2e-3, delay_samples=1)
        self.line = CommandDelay(1)
        self.rng = np.random.default_rng(seed)
        self.fraction = late_fraction

    def run_excitation(self, r, f):
        late = self.rng.random(r.size + 1) < self.fraction
        self.servo.begin_trial(r, f)
        held, k = 0.0, 0
        while self.servo.active:
            u = self.servo.step(self.plant.measurement, self.line.applied)
            if not late[k]:
                held = u  # on time; late: the plant keeps the previous command (realtime)
            self.plant.advance(self.line.push(held))
            k += 1
        return self.servo.take_record()


def test_late_commands_are_identified_from_what_was_applied():
    # 20 % of the commands late (the realtime plant holds the previous one): the
    # identification corrects the records to on time with the configured model (3 %
    # off), then twice with the model it fitted, and meets the same 2 % as on time.
    backend = LateBackend(PLANTS['rigid'], 0.2)
    settings = identify_settings(node_defaults('ilc_learner'))
    model = nominal_model_from(node_defaults('ilc_learner'), 1.0 / TS)
    seen = []
    res = run_identification(backend, settings, model, progress=lambda j, rec: seen.append(rec))
    assert all(rec.meta['late'] > 0.15 * rec.signals.shape[1] for rec in seen)
    plant = backend.plant.params
    assert res.mass_over_kf == pytest.approx(plant.mass / plant.motor_constant, rel=0.02)
    # Without the correction the same records do not support the fit (or miss the mass).
    design = plan_excitations(settings, TS)[0].design
    try:
        raw = identify(design, seen, model.motor_constant)
    except IdentificationError:
        return
    assert abs(raw.mass_over_kf / (plant.mass / plant.motor_constant) - 1.0) > 0.02


def test_late_commands_with_a_model_far_off_are_refused():
    # Where the model misses the machine (a 300 Hz mode it lacks), the correction of
    # the late commands is off by the model error: refused with the reason, not a
    # wrong model.
    backend = LateBackend(PLANTS['flex_300_z0.01'], 0.2)
    settings = identify_settings(node_defaults('ilc_learner'))
    model = nominal_model_from(node_defaults('ilc_learner'), 1.0 / TS)
    with pytest.raises(IdentificationError, match='came late'):
        run_identification(backend, settings, model)


class StallingBackend(LateBackend):
    """On time, except that the first ``stalls`` excitation trials abort half-way."""

    def __init__(self, stalls, late_in_abort):
        super().__init__(PLANTS['rigid'], 0.0)
        self.stalls, self.late_in_abort, self.calls = stalls, late_in_abort, 0

    def run_excitation(self, r, f):
        self.calls += 1
        if self.calls > self.stalls:
            return super().run_excitation(r, f)
        # The controller homes after an abort: the next run starts where this one did.
        before = copy.deepcopy((self.plant, self.servo, self.line))
        rec = super().run_excitation(r, f)
        self.plant, self.servo, self.line = before
        # What a stall of the realtime loop leaves: late commands, then the error limit.
        sig = rec.signals[:, :rec.signals.shape[1] // 2].copy()
        if self.late_in_abort:
            sig[5, -40:] = sig[5, -41]
        return TrialRecord(sig, dict(rec.meta, aborted=True,
                                     abort_reason='tracking error beyond error_limit'))


def test_an_excitation_aborted_by_late_commands_runs_again():
    settings = identify_settings(node_defaults('ilc_learner'))
    model = nominal_model_from(node_defaults('ilc_learner'), 1.0 / TS)
    backend = StallingBackend(stalls=2, late_in_abort=True)
    res = run_identification(backend, settings, model)
    plant = backend.plant.params
    assert backend.calls == 4  # two excitation trials, the first one run three times
    assert res.mass_over_kf == pytest.approx(plant.mass / plant.motor_constant, rel=0.02)
    # Three stalls in a row (two runs again) and an abort without late commands (the
    # excitation's own) are refused as before.
    for backend in (StallingBackend(stalls=3, late_in_abort=True),
                    StallingBackend(stalls=1, late_in_abort=False)):
        with pytest.raises(IdentificationError, match='aborted'):
            run_identification(backend, settings, model)


def test_lost_samples_are_bridged_up_to_a_limit():
    ex, rec, plant = excitation_record(PLANTS['rigid'])
    truth = plant.mass / plant.motor_constant
    n = rec.signals.shape[1]
    rng = np.random.default_rng(5)
    for fraction, ok in ((0.005, True), (0.02, False)):
        lost = np.sort(rng.choice(np.arange(1, n - 1), int(fraction * n), replace=False))
        sig = rec.signals.copy()
        sig[1, lost] = sig[1, lost - 1]  # as the controller records them: y held
        sig[2, lost] = sig[0, lost] - sig[1, lost]
        bad = TrialRecord(signals=sig, meta=dict(rec.meta, lost=int(lost.size),
                                                 lost_at=lost.tolist()))
        if ok:
            res = identify(ex.design, bad, KF_CONFIGURED)
            assert res.mass_over_kf == pytest.approx(truth, rel=0.02)
        else:
            with pytest.raises(IdentificationError, match='lost'):
                identify(ex.design, bad, KF_CONFIGURED)
