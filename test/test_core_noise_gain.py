"""
The noise-aware NOILC learning gain (``ilc.noise_gain``) and the previewed first trial.

The learner's estimate of the trial-to-trial noise is checked against an
independent oracle, the noise floor of a fresh loop with another seed
(:func:`fixtures.noise_floor`); the gain against the steady state of plain NOILC
on the same noise (the same seeds, one run with the gain and one without).
"""

from dataclasses import replace

from fixtures import noise_floor, shared_learner, small_config, TWO_MOVES
import numpy as np
from wirebonder_ff.core.learning import FeedforwardLearner
from wirebonder_ff.core.nominal import NominalModel
from wirebonder_ff.core.simulated_backend import SimulationBackend
from wirebonder_ff.plant_variants import config_for


def _run(noise_gain, trials=12):
    cfg = small_config(dict(TWO_MOVES), {}, {})
    backend = SimulationBackend(cfg)
    learner = shared_learner(cfg.nominal_model, noise_gain=noise_gain)
    rms = np.array(learner.run_ilc(backend, trials))
    return rms / noise_floor(cfg), learner


def test_noise_estimate_and_a_lower_steady_state():
    with_gain, learner = _run(True)
    floor = noise_floor(small_config(dict(TWO_MOVES), {}, {}))
    gains, noise = list(learner.learning_gains), learner.noise_rms
    without, plain = _run(False)
    # The estimate is the floor S v of the loop, measured from the learner's own trials,
    # biased low by design (between 1/sqrt(2) and 1 of it: the regression on the
    # predicted change takes part of the noise too; measured 0.80).
    assert 0.65 < noise / floor < 1.05
    # No slowing while the error still falls fast; lowered once it is near the noise.
    assert gains[:3] == [1.0, 1.0, 1.0]
    assert min(gains) < 0.7
    assert plain.learning_gains == [1.0] * 12
    # Plain NOILC learns the noise of every trial: its steady state is 1.2-1.4 x the
    # floor (sqrt(2) at full gain); with the gain the last trials sit lower.
    assert np.mean(with_gain[-4:]) < 0.93 * np.mean(without[-4:])
    assert min(with_gain) <= 1.15


def test_first_trial_previews_the_drive_delay():
    config = config_for('delay_2')
    model = replace(NominalModel.from_plant_parameters(config.nominal_model), delay_samples=2)
    backend = SimulationBackend(config)
    learner = shared_learner(model)
    spec = learner.initial_spec()
    assert spec.mode == 'linear' and spec.preview_samples == 2
    on_time = backend.run(spec).rms_error
    late = backend.run(spec.__class__('linear', theta=spec.theta)).rms_error
    # Two samples late, the rigid-body feedforward leaves ~5 x the error (measured 5.5 x).
    assert on_time < 0.4 * late


def _delay_2_noise_free(scaled, trials=20):
    base = config_for('delay_2')
    plant = dict(base['plant_simulator'], noise_std=0.0, encoder_resolution=0.0)
    cfg = small_config(dict(base['controller']), plant, {'model.delay_samples': 2})
    model = replace(NominalModel.from_plant_parameters(cfg.nominal_model), delay_samples=2)
    learner = FeedforwardLearner(model)
    if not scaled:
        learner._drive_delay_factor = lambda *args: 1.0
    rms = learner.run_ilc(SimulationBackend(cfg), trials)
    return learner, rms


def test_the_weight_ignores_the_resonance_a_drive_delay_adds():
    learner, scaled = _delay_2_noise_free(True)
    _, plain = _delay_2_noise_free(False)
    solver = learner.model(*_conditions(learner))[1]
    # wf relative to the peak of |SP_hat| without the drive delay: a ninth here.
    assert 0.05 < solver.wf_relative / learner.wf_relative < 0.2
    # Without noise what settles is Wf's bias (eq. 8): measured 3.5e-9 m with the weight
    # a ninth, as on the default plant (3.3e-9 m), against 1.8e-8 m tied to the resonance.
    assert scaled[-1] < 0.4 * plain[-1], (scaled[-1], plain[-1])
    assert abs(scaled[-1] / scaled[-2] - 1) < 0.05 and abs(plain[-1] / plain[-2] - 1) < 0.05
    default = FeedforwardLearner(NominalModel.from_plant_parameters(small_config().nominal_model))
    assert default.model(*_conditions(default))[1].wf_relative == default.wf_relative


def _conditions(learner):
    cfg = small_config()
    ts = cfg.plant.sample_time
    return ts, cfg.gains, 0, cfg['controller']['servo.delay_samples']
