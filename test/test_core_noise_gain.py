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
