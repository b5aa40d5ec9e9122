"""
The force ripple read off the identification's excitation trials (core/force_ripple.py).

The trials run on the core simulation of plants with a ripple of 2-5 % over
20-40 mm at phases of -2..1 rad (the excitation travels 30 mm each way), the
default plant (no ripple) and a drive delay of 2 samples (the largest share of
the non-periodic error a plant without ripple gave, 0.14). The estimator sees
the records and the identified model only; the plant's parameters are the
oracle.
"""

from dataclasses import replace
import functools
import math

import numpy as np
import pytest

from wirebonder_ff.core.force_ripple import (estimate_force_ripple, LEAST_EXPLAINED,
                                             RippleEstimate)
from wirebonder_ff.core.identify_run import (identification_from_state, identification_state,
                                             plan_excitations)
from wirebonder_ff.core.learning import FeedforwardLearner
from wirebonder_ff.core.simulated_backend import SimulationBackend
from wirebonder_ff.identify_report import identification_section
from wirebonder_ff.plant_variants import config_for


class _Recording:
    """A simulation backend that keeps the excitation records."""

    def __init__(self, config):
        self.backend = SimulationBackend(config)
        self.records = []

    def __getattr__(self, name):
        return getattr(self.backend, name)

    def run_excitation(self, reference, feedforward):
        rec = self.backend.run_excitation(reference, feedforward)
        self.records.append(rec)
        return rec


class _LateRecording(_Recording):
    """
    Excitation trials in which a seeded share of the commands comes late.

    At a late sample the plant keeps the previous command, as the realtime plant
    does when the controller's answer misses its period.
    """

    def __init__(self, config, fraction, seed=3):
        super().__init__(config)
        self.rng = np.random.default_rng(seed)
        self.fraction = fraction

    def run_excitation(self, reference, feedforward):
        loop = self.backend.loop
        controller, plant, line = loop.controller, loop.plant, loop.delay
        late = self.rng.random(len(reference) + 10_000) < self.fraction
        controller.begin_trial(np.asarray(reference), np.asarray(feedforward),
                               {'excitation': True})
        held, k = line.applied, 0
        while controller.active:
            u = controller.step(plant.measurement, line.applied)
            if not late[k]:
                held = u
            plant.advance(line.push(held))
            k += 1
        rec = controller.take_record()
        rec.meta['excitation'] = True
        self.records.append(rec)
        return rec


@functools.lru_cache(maxsize=None)
def identified(variant, phase=0.0, late=0.0, **plant):
    """Identify a variant's plant; return (config, learner, result, backend)."""
    config = config_for(variant, {'plant_simulator': {'ros__parameters': {
        'force_ripple.phase': phase, **plant}}})
    backend = _LateRecording(config, late) if late else _Recording(config)
    learner = FeedforwardLearner.from_parameters(config['ilc_learner'])
    result = learner.identify(backend)
    return config, learner, result, backend


@pytest.mark.parametrize('variant, phase', [('ripple_2pct_20mm', 1.0),
                                            ('ripple_5pct_40mm', -2.0)])
def test_the_ripple_is_found_with_its_period_amplitude_and_phase(variant, phase):
    config, _, result, _ = identified(variant, phase)
    truth = config.plant
    est = result.force_ripple
    assert est.found
    assert est.explained > 0.95
    # The period within 0.3 % (measured 0.14 %), over 0.75-1.5 periods of travel.
    assert est.period == pytest.approx(truth.ripple_period, rel=3e-3)
    assert est.amplitude == pytest.approx(truth.ripple_amplitude, rel=0.03)
    assert math.remainder(est.phase - phase, 2 * math.pi) == pytest.approx(0.0, abs=0.05)
    assert est.travel == pytest.approx(0.03, rel=0.01)
    assert 0.0 < est.period_std < 1e-3 * est.period
    assert 'force_ripple' in result.as_dict()


@pytest.mark.parametrize('variant, plant', [('default', ()),
                                            ('delay_2', ()),
                                            ('default', (('force_ripple.amplitude', 0.02),
                                                         ('force_ripple.period', 0.0075)))])
def test_no_ripple_is_found_without_one_or_with_one_periodic_in_time(variant, plant):
    # The last plant's ripple advances one period per excitation period (15 mm/s x
    # 0.5 s = 7.5 mm): it is periodic in time like the loop, invisible to the estimate.
    *_, result, backend = identified(variant, **dict(plant))
    est = result.force_ripple
    assert not est.found
    assert est.explained < LEAST_EXPLAINED
    assert len(backend.records) == 2


@pytest.mark.parametrize('variant', ['ripple_2pct_20mm', 'default'])
def test_late_commands_are_regressed_not_taken_for_a_ripple(variant):
    # 3 % of the excitation's commands late (realtime saw 2-3 %): their response is
    # regressed besides the ripple's and does not count in the share explained.
    _, _, result, backend = identified(variant, 0.5, late=0.03)
    late = [int(np.count_nonzero(rec.u_applied != rec.u)) for rec in backend.records]
    assert min(late) > 50, late
    est = result.force_ripple
    if variant == 'default':
        assert not est.found and est.explained < 0.1
        return
    assert est.found and est.explained > 0.9
    assert est.period == pytest.approx(0.02, rel=5e-3)
    assert est.amplitude == pytest.approx(0.02, rel=0.05)
    assert math.remainder(est.phase - 0.5, 2 * math.pi) == pytest.approx(0.0, abs=0.05)


def test_the_estimate_validates_its_records():
    _, learner, result, backend = identified('ripple_2pct_20mm', 1.0)
    design = plan_excitations(learner.identify_settings, backend.sample_time)[0].design
    # The learner keeps the drive's delay in its model; the loop's is the backend's.
    model = replace(result.nominal_model(), servo_rate_hz=1.0 / backend.sample_time,
                    delay_samples=result.delay_samples + backend.delay_samples)
    with pytest.raises(ValueError, match='no excitation records'):
        estimate_force_ripple(design, [], model, backend.gains)
    short = replace(design, periods=design.periods + 3)
    with pytest.raises(ValueError, match='the design needs'):
        estimate_force_ripple(short, backend.records, model, backend.gains)
    # The records as given reproduce the identification's own estimate.
    again = estimate_force_ripple(design, backend.records, model, backend.gains)
    assert again == result.force_ripple


def test_the_estimate_is_persisted_with_the_identification():
    *_, result, _ = identified('ripple_2pct_20mm', 1.0)
    back = identification_from_state(*identification_state(result))
    assert back.force_ripple == result.force_ripple
    assert RippleEstimate.from_dict(result.force_ripple.as_dict()) == result.force_ripple
    header = identification_state(result)[1]
    header.pop('force_ripple')   # a state written before the estimate existed
    assert identification_from_state(identification_state(result)[0], header).force_ripple \
        is None


def test_the_fit_takes_the_found_period_unless_one_is_given():
    config, learner, result, _ = identified('ripple_2pct_20mm', 1.0)
    assert learner.fit_ripple_period == result.force_ripple.period
    given = FeedforwardLearner.from_parameters({**config['ilc_learner'],
                                                'fit.ripple_period': 0.021})
    given.identification = result
    assert given.fit_ripple_period == 0.021
    *_, plain, _ = identified('default')
    learner.identification = plain
    try:
        assert learner.fit_ripple_period == 0.0
    finally:
        learner.identification = result
    assert np.isfinite(result.force_ripple.period)


def test_the_report_states_the_found_ripple_against_the_truth(tmp_path):
    *_, result, _ = identified('ripple_2pct_20mm', 1.0)
    truth = {'force_ripple': {'period': 0.02, 'amplitude': 0.02, 'phase': 1.0},
             'mass_over_kf': 0.06}
    ident = {**result.as_dict(), 'truth': truth}
    lines = identification_section({'identification': ident}, tmp_path)
    (line,) = [x for x in lines if x.startswith('- force ripple')]
    assert f'{1e3 * result.force_ripple.period:.5g} mm' in line
    assert 'truth 2 % over 20 mm, phase 1 rad' in line and 'take this period' in line
    ident['force_ripple'] = {**ident['force_ripple'], 'found': False}
    ident['truth'] = {**truth, 'force_ripple': {'period': 0.02, 'amplitude': 0.0,
                                                'phase': 0.0}}
    lines = identification_section({'identification': ident}, tmp_path)
    (line,) = [x for x in lines if x.startswith('- force ripple')]
    assert line.startswith('- force ripple: none found') and 'the truth has none' in line
