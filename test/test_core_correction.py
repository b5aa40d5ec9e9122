"""
Learning from what was applied: late commands corrected with the model, closed form.

A simulated trial of the delay-1 loop in which a seeded random 5-30 % of the commands
come late (the plant keeps applying the previous one, as the realtime plant does) is
compared with the same trial (same plant, same noise) where every command is on time.
The record's ``u_applied`` row carries what was applied; ``corrected_error`` adds
``SP_hat (u_applied - u)`` so that the NOILC update from the late trial equals the
update from the on-time trial up to the model error ``(SP - SP_hat) delta``:

- with an exact linear model (nominal = truth, saturation negligible, no noise) that
  residual is round-off: 1e-9 of the update;
- with the default nominal model (mass +3.3 %, Kf -2.7 %, damping 2.5 for 3) and the
  default noise, saturation negligible, the residual is the model's relative error
  times ``SP delta``: bounded by 10 % of ``|SP_hat delta|`` in the error and 10 % of
  the update's change from delta (model error of a few percent, with margin).

Not covered: the saturation. The linear SP_hat has the small-signal gain, so where
the commands are deep in the tanh (the feedback-only first trial of the default
plant peaks near 0.7 of i_max) the correction is off by up to the local gain loss
(measured once: 40 % of the effect); NOILC's iterations absorb it as any model error.
"""

from fixtures import small_config, TWO_MOVES
import numpy as np
import pytest
from wirebonder_ff.core import learning
from wirebonder_ff.core.config import servo_from
from wirebonder_ff.core.correction import bad_fraction, corrected_error, on_time_record
from wirebonder_ff.core.feedforward import compute_feedforward
from wirebonder_ff.core.learning import FeedforwardLearner
from wirebonder_ff.core.plant import HammersteinPlant
from wirebonder_ff.core.reference import task_reference
from wirebonder_ff.core.trials import CommandDelay

EXACT = ({'noise_std': 0.0, 'encoder_resolution': 0.0, 'i_max': 1e6},
         {'model.mass': 0.9, 'model.motor_constant': 15.0, 'model.damping': 3.0})
NOMINAL = ({'i_max': 1e6}, {})  # the default nominal model and noise, no saturation


def trial(cfg, f, late):
    """One trial of the delay-d loop; at samples where ``late`` the command is late."""
    c = cfg['controller']
    ts = cfg.plant.sample_time
    plant = HammersteinPlant(cfg.plant)
    servo = servo_from(c, ts)
    line = CommandDelay(c['servo.delay_samples'])
    r = task_reference(cfg.task, ts)
    servo.begin_trial(r, f)
    held, k = 0.0, 0
    while servo.active:
        u = servo.step(plant.measurement, line.applied)
        if not (k < late.size and late[k]):
            held = u  # on time: the newest command; late: the previous one is kept
        plant.advance(line.push(held))
        k += 1
    return servo.take_record()


def setup(exact):
    plant, learner = EXACT if exact else NOMINAL
    cfg = small_config(dict(TWO_MOVES, error_limit=0.05), plant, learner)
    ts = cfg.plant.sample_time
    learn = FeedforwardLearner(cfg.nominal_model)
    r = task_reference(cfg.task, ts)
    sp, solver = learn.model(ts, cfg.gains, cfg.task.settle_samples(ts),
                             cfg['controller']['servo.delay_samples'])
    return cfg, r, sp, solver


@pytest.mark.parametrize('exact', [True, False])
@pytest.mark.parametrize('fraction', [0.05, 0.3])
def test_corrected_update_equals_the_on_time_one(exact, fraction):
    cfg, r, sp, solver = setup(exact)
    assert cfg['controller']['servo.delay_samples'] >= 1  # the realtime loop (default 2)
    f = np.zeros_like(r)
    on_time = trial(cfg, f, np.zeros(r.size, dtype=bool))
    assert on_time.meta['late'] == 0 and np.array_equal(on_time.u_applied, on_time.u)
    assert np.shares_memory(corrected_error(on_time, sp), on_time.signals)  # as it is
    late = np.random.default_rng(7).random(r.size) < fraction
    rec = trial(cfg, f, late)
    # The record knows which commands were not applied (all late ones whose report
    # came within the trial, and where the held command differed).
    delta = rec.u_applied - rec.u
    assert rec.meta['late'] == np.count_nonzero(delta) > 0.5 * fraction * r.size
    assert bad_fraction(rec) == 0.0  # late commands are not bad samples
    correction = sp.apply(delta)
    e_c = corrected_error(rec, sp)
    assert np.array_equal(e_c, rec.e + correction)
    residual = np.max(np.abs(e_c - on_time.e))
    effect = np.max(np.abs(rec.e - on_time.e))  # what the late commands did
    update = solver.update(on_time.e, f).f
    change = np.max(np.abs(solver.update(rec.e, f).f - update))
    off = np.max(np.abs(solver.update(e_c, f).f - update))
    if exact:
        assert residual <= 1e-9 * effect, (residual, effect)
        assert off <= 1e-9 * np.max(np.abs(update)), (off, np.max(np.abs(update)))
    else:
        assert residual <= 0.1 * np.max(np.abs(correction)), (residual, effect)
        assert off <= 0.1 * change, (off, change)
    print(f'exact {exact} late {fraction:.0%}: effect {effect:.3g} m, residual '
          f'{residual:.3g} m; update change {change:.3g} A uncorrected, {off:.3g} A '
          'corrected')


def test_lost_samples_are_bridged():
    cfg, r, sp, _ = setup(True)
    rec = trial(cfg, np.zeros_like(r), np.zeros(r.size, dtype=bool))
    rec.meta['lost_at'] = [100, 101, 500]
    rec.meta['lost'] = 3
    e = corrected_error(rec, sp)
    assert e[100] == pytest.approx(rec.e[99] + (rec.e[102] - rec.e[99]) / 3)
    assert e[500] == pytest.approx(0.5 * (rec.e[499] + rec.e[501]))
    assert np.array_equal(np.delete(e, [100, 101, 500]), np.delete(rec.e, [100, 101, 500]))
    assert bad_fraction(rec) == 3 / r.size


@pytest.mark.parametrize('fraction', [0.05, 0.3])
def test_on_time_record_equals_the_on_time_trial(fraction):
    # Exact linear model: the corrected record (error and command) is the trial with
    # every command on time, to round-off; the feedback's part by superposition.
    cfg, r, sp, _ = setup(True)
    f = 0.5 * np.sin(np.arange(r.size) * 2 * np.pi * 37 * cfg.plant.sample_time)
    on_time = trial(cfg, f, np.zeros(r.size, dtype=bool))
    assert on_time_record(on_time, sp, cfg.gains) is on_time  # nothing to correct
    rec = trial(cfg, f, np.random.default_rng(11).random(r.size) < fraction)
    fixed = on_time_record(rec, sp, cfg.gains)
    assert fixed.meta['late'] == 0 and fixed.meta['on_time_corrected'] > 0
    for row in ('e', 'y', 'u', 'u_applied'):
        err = np.max(np.abs(getattr(fixed, row) - getattr(on_time, row)))
        scale = np.max(np.abs(getattr(rec, row) - getattr(on_time, row)))
        assert scale > 0 and err <= 1e-9 * scale, (row, err, scale)
    assert np.array_equal(fixed.f, rec.f) and np.array_equal(fixed.r, rec.r)


class LateTrials:
    """The delay-d loop run trial after trial on one plant; ``late_trial`` has late commands."""

    def __init__(self, cfg, late_trial, fraction):
        c = cfg['controller']
        self.sample_time = cfg.plant.sample_time
        self.gains, self.delay_samples = cfg.gains, c['servo.delay_samples']
        self.settle_samples = cfg.task.settle_samples(self.sample_time)
        self.reference = task_reference(cfg.task, self.sample_time)
        self.plant, self.servo = HammersteinPlant(cfg.plant), servo_from(c, self.sample_time)
        self.line = CommandDelay(self.delay_samples)
        self.late_trial, self.fraction, self.trials = late_trial, fraction, 0

    def run(self, spec):
        r = self.reference
        f, _ = compute_feedforward(spec, r, self.sample_time, self.delay_samples)
        rng = np.random.default_rng(self.trials)
        late = rng.random(r.size + 1) < (self.fraction if self.trials == self.late_trial else 0)
        self.trials += 1
        self.servo.begin_trial(r, f, {'task_id': 'late-test'})
        held, k = 0.0, 0
        while self.servo.active:
            u = self.servo.step(self.plant.measurement, self.line.applied)
            if not late[k]:
                held = u
            self.plant.advance(self.line.push(held))
            k += 1
        return self.servo.take_record()


def test_a_trial_with_late_commands_is_judged_by_its_corrected_error(monkeypatch):
    # Trial 4 of 5 has 10 % late commands: its raw error is many times the best one,
    # which the divergence guard (factor 2) would take for divergence. Near the floor
    # what the late commands did is more than the error left to learn: the trial is
    # not learned from (the update would teach the correction's residual, the model
    # error times that), nothing is rolled back, and trial 5 runs the same f on time.
    cfg = small_config(dict(TWO_MOVES, error_limit=0.05), *NOMINAL)
    backend = LateTrials(cfg, 3, 0.1)
    learner = FeedforwardLearner.from_parameters(cfg['ilc_learner'], divergence_factor=2.0)
    rms = learner.run_ilc(backend, 5)
    assert rms[3] > 10.0 * min(rms[:3]), rms  # raw: what the late commands did
    assert [e for e in learner.events if e.startswith('trial 4')] == [
        e for e in learner.events if 'not learned from: its late commands' in e], learner.events
    assert not any('rolled back' in e for e in learner.events), learner.events
    assert rms[4] < 1.5 * rms[2], rms  # the f of trial 4 again, on time
    # Without the doubt (the corrected rms taken as exact) trial 4 is rolled back.
    backend = LateTrials(cfg, 3, 0.1)
    strict = FeedforwardLearner.from_parameters(cfg['ilc_learner'], divergence_factor=2.0)
    monkeypatch.setattr(learning, 'LATE_CORRECTION_DOUBT', 0.0)
    strict.run_ilc(backend, 4)
    assert any(e.startswith('trial 4') and 'rolled back' in e for e in strict.events), \
        strict.events
