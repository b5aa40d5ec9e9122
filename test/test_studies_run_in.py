"""
The run-in trials of the extrapolation study (``studies.measured_trial``).

A trial starts from the state the previous one left. On a stage with 5 % Coulomb
friction a poor trial leaves the stage creeping back to the start for longer than
the settle, so the next trial inherits its error: the oracle here is the truth's own
inverse (the plant's m/Kf, d/Kf, F_c/Kf, v_s and i_max as a ``coulomb`` feedforward),
measured right after a poor feedforward and after the run-in trials, against its
value when repeated many times.
"""

from types import SimpleNamespace

import numpy as np
import pytest

from wirebonder_ff.core.feedforward import FeedforwardSpec
from wirebonder_ff.core.simulated_backend import SimulationBackend
from wirebonder_ff.plant_variants import config_for
from wirebonder_ff.studies import measured_trial, RUN_IN_TRIALS, same_feedforward
from wirebonder_ff.studies import single_move


class _Record:
    """The metadata of a trial record."""

    def __init__(self, index, aborted):
        self.meta = {'aborted': aborted, 'index': index}


class _Driver:
    """Count trials; abort the ones listed."""

    def __init__(self, aborted=()):
        self.specs = []
        self.aborted = set(aborted)

    def trial(self, spec):
        self.specs.append(spec)
        index = len(self.specs) - 1
        return _Record(index, index in self.aborted)


def test_measured_trial_runs_the_run_in_trials_with_the_same_feedforward_first():
    spec = FeedforwardSpec('linear', theta=(0.2, 0.06))
    driver = _Driver()
    rec = measured_trial(driver, spec)
    assert len(driver.specs) == RUN_IN_TRIALS + 1 and all(s is spec for s in driver.specs)
    assert rec.meta['index'] == RUN_IN_TRIALS
    driver = _Driver(aborted={0})
    assert measured_trial(driver, spec, run_in=2).meta['aborted'] and len(driver.specs) == 1
    driver = _Driver()
    assert measured_trial(driver, spec, run_in=0).meta['index'] == 0


@pytest.fixture(scope='module')
def friction_backend():
    config = config_for('friction_5pct')
    backend = SimulationBackend(config)
    backend.set_task(single_move(config.task, 0.006, 30.0))
    return config.plant, backend


def test_run_in_removes_the_previous_trials_friction_transient(friction_backend):
    p, backend = friction_backend
    kf = p.motor_constant
    truth = FeedforwardSpec('wiener', theta=(p.damping / kf, p.mass / kf,
                                             p.friction_coulomb / kf),
                            phi=p.i_max, bases=('velocity', 'acceleration', 'coulomb'),
                            coulomb_velocity=p.friction_smoothing_velocity)
    poor = FeedforwardSpec('linear', theta=(0.8, 0.0625))  # the linear fit on 5 % friction
    for _ in range(3):
        backend.run(truth)
    repeated = np.mean([backend.run(truth).rms_error for _ in range(2)])
    backend.run(poor)
    right_after = backend.run(truth).rms_error
    backend.run(poor)
    after_run_in = measured_trial(SimpleNamespace(trial=backend.run), truth).rms_error
    assert right_after > 20.0 * repeated  # the creep back to the start (27 um)
    assert after_run_in < 1.3 * repeated


def test_same_feedforward_to_nine_digits_and_nothing_else():
    a = FeedforwardSpec('wiener', theta=(0.2, 0.06), phi=10.0, preview_samples=1)
    assert same_feedforward(a, FeedforwardSpec('wiener', theta=(0.2 * (1 + 1e-12), 0.06),
                                               phi=10.0, preview_samples=1))
    for other in (FeedforwardSpec('wiener', theta=(0.2 * (1 + 1e-6), 0.06), phi=10.0,
                                  preview_samples=1),
                  FeedforwardSpec('wiener', theta=(0.2, 0.06), phi=10.0),
                  FeedforwardSpec('wiener', theta=(0.2, 0.06), phi=10.001, preview_samples=1),
                  FeedforwardSpec('wiener', theta=(0.2, 0.06), phi=10.0, preview_samples=1,
                                  nonlinearity='algebraic'),
                  FeedforwardSpec('linear', theta=(0.2, 0.06), preview_samples=1),
                  FeedforwardSpec('wiener', theta=(0.2, 0.06, 0.1), phi=10.0, preview_samples=1,
                                  bases=('velocity', 'acceleration', 'coulomb'))):
        assert not same_feedforward(a, other), other
    c = FeedforwardSpec('linear', theta=(0.2, 0.06, 0.1), bases=('velocity', 'acceleration',
                                                                 'coulomb'))
    assert not same_feedforward(c, FeedforwardSpec('linear', theta=(0.2, 0.06, 0.1),
                                                   bases=c.bases, coulomb_velocity=0.002))
    # the inverse, its refinement and its lag count as well
    lag = ('velocity', 'acceleration', 'coulomb', 'jerk', 'snap')
    s = FeedforwardSpec('wiener', theta=(0.2, 0.06, 0.1, 5e-6, 6e-9), phi=10.0, bases=lag,
                        inverse='simulated', current_lag=8e-5, refine_iterations=8)
    assert same_feedforward(s, FeedforwardSpec(**{**s.__dict__}))
    for change in ({'inverse': 'bases', 'current_lag': 0.0, 'refine_iterations': 0},
                   {'refine_iterations': 0}, {'current_lag': 7e-5}):
        assert not same_feedforward(s, FeedforwardSpec(**{**s.__dict__, **change})), change
