"""
The learner built from the ilc_learner parameter table, offline as in the node.

``reproduce --offline`` (:class:`wirebonder_ff.offline_driver.OfflineDriver`) once
built its learner from four of the table's parameters and silently ran with the
defaults of ``ilc.max_bad_fraction`` and ``ilc.divergence_factor``. The learner
is now built by :meth:`FeedforwardLearner.from_parameters` in the driver and in
the ``ilc_learner`` node; these tests fail with the old driver.
"""

import math

from fixtures import small_config
import numpy as np
import pytest
from wirebonder_ff.core.config import nominal_model_from
from wirebonder_ff.core.learning import FeedforwardLearner
from wirebonder_ff.core.trials import TrialRecord
from wirebonder_ff.offline_driver import OfflineDriver

SHORT_TASK = {'task.distances': [0.01], 'task.accelerations': [50.0], 'task.dwell': 0.01,
              'task.lead': 0.01, 'task.settle': 0.02}

LEARNER = {'model.mass': 0.95, 'model.motor_constant': 14.0, 'model.damping': 2.0,
           'ilc.wf_relative': 1e-5, 'ilc.we': 2.0, 'fit.grid_points': 12,
           'ilc_bf.w_relative': 1e-7, 'ilc.max_bad_fraction': 0.2,
           'ilc.divergence_factor': 5.0, 'ilc.initial': 'zero'}


class ScriptedBackend:
    """A trial backend whose trials have prescribed rms errors and rejected samples."""

    def __init__(self, backend, script):
        self.sample_time = backend.sample_time
        self.gains = backend.gains
        self.settle_samples = backend.settle_samples
        self.reference = backend.reference
        self.script = list(script)  # (rms error [m], rejected samples) per trial

    def run(self, spec):
        rms, rejected = self.script.pop(0)
        r = self.reference
        n = r.size
        f = np.zeros(n) if spec.mode == 'none' else np.asarray(spec.signal, dtype=float)
        e = np.full(n, rms)
        return TrialRecord(signals=np.vstack([r, r - e, e, f, f]),
                           meta={'task_id': 'scripted', 'samples': n, 'rejected': rejected})


def test_the_offline_driver_takes_every_learner_parameter_from_the_config():
    config = small_config(controller=SHORT_TASK, learner=LEARNER)
    learner = OfflineDriver(config).learner
    assert learner.max_bad_fraction == 0.2
    assert learner.divergence_factor == 5.0 and learner.initial == 'zero'
    assert (learner.wf_relative, learner.we, learner.grid_points,
            learner.ilc_bf_w_relative) == (1e-5, 2.0, 12, 1e-7)
    assert learner.nominal_model == nominal_model_from(config['ilc_learner'], 2000.0)


@pytest.mark.parametrize('factor, rolled_back', [(5.0, False), (2.5, True)])
def test_the_offline_divergence_guard_uses_the_configured_factor(factor, rolled_back):
    # Trial 2 has 3 x the rms error of trial 1: a rollback at factor 2.5, none at 5.
    config = small_config(controller=SHORT_TASK,
                          learner={**LEARNER, 'ilc.divergence_factor': factor})
    driver = OfflineDriver(config)
    backend = ScriptedBackend(driver.backend, [(1e-4, 0), (3e-4, 0), (1e-4, 0)])
    driver.learner.run_ilc(backend, 3)
    events = [e for e in driver.learner.events if 'rolled back' in e]
    assert bool(events) == rolled_back, driver.learner.events
    if rolled_back:
        assert events[0].startswith('trial 2: rms 0.0003 m > 2.5 x best')


@pytest.mark.parametrize('fraction, skipped', [(0.2, False), (0.01, True)])
def test_the_offline_learner_uses_the_configured_bad_sample_fraction(fraction, skipped):
    # 10 % of the samples of trial 1 rejected: learned from at 0.2, not at 0.01.
    config = small_config(controller=SHORT_TASK,
                          learner={**LEARNER, 'ilc.max_bad_fraction': fraction})
    driver = OfflineDriver(config)
    n = driver.backend.reference.size
    backend = ScriptedBackend(driver.backend, [(1e-4, n // 10), (1e-4, 0)])
    driver.learner.run_ilc(backend, 2)
    events = [e for e in driver.learner.events if 'not learned from' in e]
    assert bool(events) == skipped, driver.learner.events


def test_from_parameters_builds_what_the_constructor_builds():
    # From the nominal feedforward: a feedback-only first trial of the whole default
    # task passes the error limit at the default loop delay 2.
    config = small_config(learner={**LEARNER, 'ilc.initial': 'nominal'})
    values = config['ilc_learner']
    built = FeedforwardLearner.from_parameters(values, divergence_factor=math.inf)
    assert built.divergence_factor == math.inf and built.max_bad_fraction == 0.2
    assert built.nominal_model.mass == 0.95 and built.nominal_model.modes == []
    # Keyword-only: a positional call (the cause of the bug) is refused.
    with pytest.raises(TypeError):
        FeedforwardLearner(config.nominal_model, 1e-6)
    # New parameters keep the learned state and rebuild the cached models.
    backend = OfflineDriver(config).backend
    built.run_ilc(backend, 1)
    sp = built.process_sensitivity(backend.sample_time, backend.gains)
    built.apply_parameters({**values, 'model.mass': 1.2, 'ilc.divergence_factor': 3.0})
    assert built.noilc_rms and built.feedforward is not None
    assert built.divergence_factor == 3.0 and built.nominal_model.mass == 1.2
    assert built.process_sensitivity(backend.sample_time, backend.gains) is not sp
