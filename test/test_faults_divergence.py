"""
Diverging NOILC: a badly wrong nominal model; the divergence guard rolls back and reports.

Found offline first (the core: SimulationBackend + FeedforwardLearner, the short task,
10 mm error limit unless said, from feedback only: ``ilc.initial: zero``, loop delay
``servo.delay_samples: 0``; at d = 1 (and the default 2) the 0.1 x model's SP_hat (the gains
with a model ten times too light, plus z^-1) is an unstable closed loop, which the
learner refuses before any trial, and 4 x with the 2 mm limit aborts one trial
earlier; the guard is what is tested here, not the delay): with the
learner's ``model.mass`` far from the truth, plain NOILC (guard off) makes the error grow
trial over trial. At high frequencies
SP / SP_hat is about m_hat / m; the update converges only where |1 - m_hat / m| < 1,
and a model far too light converges in the low band, then lets the error creep back:

- ``model.mass`` 0.1 x (0.093 kg), 12 trials: 0.51 mm -> 79 um at trial 6, then up to
  208 um at trial 12. The guard rolls back to the best f at trial 11 and raises
  wf_relative tenfold; the learned f ends as good as the best trial.
- ``model.mass`` 4 x, 12 trials: 0.51 mm -> 0.81 -> 1.96 mm; after three rollbacks
  (wf_relative up to 1e-3) run_ilc stops with a LearningError ("NOILC diverges ..."),
  keeping the best f.
- 3 x never exceeds the default factor of 2 (0.51 -> 1.0 mm), 2.5 x does once.
- With the default 2 mm error limit, 4 x aborts its trial 3: an abort counts as
  divergence (rolled back, and after three rollbacks run_ilc stops).

Through the nodes (lockstep, three processes) the 0.1 x case gives the same trials,
events and learned f as the core.

These figures are plain NOILC's: ``ilc.noise_gain`` and ``ilc.saturation_model`` are off
here. With it on, what the
wrong SP_hat does not predict counts as noise and lowers the learning gain once the
error stops falling, which slows the divergence (4 x with the guard: rolled back twice
and kept the best f instead of stopping after three rollbacks).
"""

import functools
import math

from node_client import config_dict, node_set, write_config
import numpy as np
import pytest
from ros_harness import ros_context
from wirebonder_ff.core.config import config_from_dict
from wirebonder_ff.core.feedforward import FeedforwardSpec
from wirebonder_ff.core.learning import FeedforwardLearner, LearningError
from wirebonder_ff.core.persistence import load_state
from wirebonder_ff.core.simulated_backend import SimulationBackend

pytestmark = pytest.mark.slow

TRUE_MASS = 0.9
#: Plain NOILC: what a wrong SP_hat fails to predict also lowers the noise-aware gain
#: (ilc.noise_gain), which slows the divergence the guard is tested against.
NOISE_GAIN = False
#: Plain NOILC through the linear SP_hat: the saturation's slope (ilc.saturation_model)
#: changes the trials at which the divergence shows (the figures above are without it).
SATURATION_MODEL = False
NOMINAL_MASS = 0.93  # the default nominal model (+3 %)


def _data(mass_factor, trials=10, error_limit=None):
    loop = {'servo.delay_samples': 0}  # see the module docstring
    controller = dict(loop, **({} if error_limit is None else {'error_limit': error_limit}))
    return config_dict(plant=loop, controller=controller,
                       learner={'model.mass': NOMINAL_MASS * mass_factor,
                                'ilc.trials': trials, 'ilc.initial': 'zero',
                                'ilc.noise_gain': NOISE_GAIN,
                                'ilc.saturation_model': SATURATION_MODEL})


def _learner(config, guard=True):
    off = {} if guard else {'divergence_factor': math.inf}
    return FeedforwardLearner.from_parameters(config['ilc_learner'],
                                              config['controller']['servo_rate_hz'], **off)


@functools.lru_cache(maxsize=None)
def offline(mass_factor, trials=10, error_limit=None, guard=True):
    """
    Run NOILC in the core; return the outcome and the learned f re-run once.

    Returns
    -------
    dict
        ``rms`` (per trial), ``events``, ``error`` (LearningError text or None),
        ``rerun`` (rms of one more trial with the learned ``feedforward``), ``noilc_rms``,
        ``learned`` (the learner's ``feedforward``), ``best_f`` (f of the best trial).

    """
    config = config_from_dict(_data(mass_factor, trials, error_limit))
    backend = SimulationBackend(config)
    learner = _learner(config, guard)
    rms, signals = [], []

    def progress(j, rec):
        rms.append(rec.rms_error)
        signals.append(rec.f.copy())

    try:
        learner.run_ilc(backend, trials, progress=progress)
        error = None
    except LearningError as err:
        error = str(err)
    rerun = None
    if learner.feedforward is not None:
        spec = FeedforwardSpec('ilc', signal=tuple(learner.feedforward))
        rerun = backend.run(spec).rms_error
    return {'rms': rms, 'events': list(learner.events), 'error': error, 'rerun': rerun,
            'noilc_rms': list(learner.noilc_rms), 'learned': learner.feedforward,
            'best_f': signals[int(np.argmin(rms))]}


def test_plain_noilc_diverges_with_a_light_model_and_the_guard_rolls_back():
    plain = offline(0.1, trials=12, error_limit=0.01, guard=False)
    guarded = offline(0.1, trials=12, error_limit=0.01)
    # Plain NOILC: the error grows again after its best trial, to more than twice that.
    best = min(plain['rms'])
    assert plain['rms'].index(best) < 8 and plain['rms'][-1] > 2.0 * best, plain['rms']
    assert plain['events'] == [] and plain['error'] is None
    # Guarded: rolled back and wf_relative raised, reported per event.
    assert guarded['error'] is None
    rollbacks = [e for e in guarded['events'] if 'rolled back to the best f' in e]
    assert len(rollbacks) >= 1, guarded['events']
    assert 'wf_relative raised to 1e-05' in rollbacks[0], rollbacks
    # The learned f is as good as the best trial (plain NOILC's last f is not).
    best = min(guarded['rms'])
    assert guarded['rerun'] <= 1.25 * best, (guarded['rerun'], guarded['rms'])
    assert plain['rerun'] > 2.0 * min(plain['rms'])
    print('plain', plain['rms'], '\nguarded', guarded['rms'], guarded['events'],
          'rerun', guarded['rerun'])


def test_a_heavy_model_diverges_until_run_ilc_stops_keeping_the_best_f():
    out = offline(4.0, trials=12, error_limit=0.01)
    assert out['error'] is not None and 'NOILC diverges' in out['error'], out
    assert 'after 3 rollbacks' in out['error'] and 'kept the best f' in out['error']
    raised = [e.split('raised to ')[1] for e in out['events']]
    assert raised == ['1e-05', '0.0001', '0.001'], out['events']
    assert out['rerun'] <= 1.25 * min(out['rms']), (out['rerun'], out['rms'])
    assert out['noilc_rms'] == out['rms']  # the history of the failed call is kept
    print(out['rms'], out['error'])


def test_a_divergence_that_hits_the_error_limit_is_rolled_back():
    # 4 x with the default 2 mm limit: the update after the best trial aborts at the
    # error limit. That counts as divergence: roll back to the best f (the next trial,
    # after homing, repeats the best), raise wf_relative; after three such rollbacks
    # run_ilc stops, keeping the best f, and the history of the call.
    out = offline(4.0, trials=10)
    assert out['error'] is not None and 'NOILC diverges' in out['error'], out
    assert 'aborted at the error limit after 3 rollbacks' in out['error'], out['error']
    assert 'kept the best f' in out['error']
    assert [e.split(':')[0] for e in out['events']] == ['trial 3', 'trial 5', 'trial 7']
    assert all('rolled back to the best f' in e for e in out['events']), out['events']
    raised = [e.split('raised to ')[1] for e in out['events']]
    assert raised == ['1e-05', '0.0001', '0.001'], out['events']
    best = min(out['rms'])
    for j in (3, 5, 7):  # the trial after each rollback runs the best f again
        assert out['rms'][j] == pytest.approx(best, rel=1e-3), out['rms']
    np.testing.assert_array_equal(out['learned'], out['best_f'])
    assert out['rerun'] <= 1.01 * best
    assert out['noilc_rms'] == out['rms'], out


@pytest.mark.parametrize('mass_factor, trials', [(0.1, 10), (2.5, 12)])
def test_run_ilc_ends_with_an_f_as_good_as_its_best_trial(mass_factor, trials):
    out = offline(mass_factor, trials=trials, error_limit=0.01)
    assert out['error'] is None
    assert out['rerun'] <= 1.25 * min(out['rms']), (out['rerun'], out['rms'], out['events'])


@pytest.mark.ros
@pytest.mark.timeout(120)
def test_the_guard_acts_through_the_nodes(tmp_path):
    data = _data(0.1, trials=12, error_limit=0.01)
    params = write_config(tmp_path / 'params.yaml', data)
    state = tmp_path / 'params_learner_state' / 'learner_state.npz'
    with ros_context() as ros:
        with node_set(ros, params) as (client, _):
            ok, reply = client.trigger('ilc_learner/run_ilc', timeout=90.0)
            assert ok, f'{reply}\n{client.logs()}'
            # One more trial with the learned f, as persisted by the learner.
            learned = load_state(state)[0]['feedforward']
            client.set_ok('controller', {'feedforward.signal': [float(v) for v in learned]})
            client.set_ok('controller', {'feedforward.mode': 'ilc'})
            records = client.collect_records()
            rerun = client.run_trial(records)
    core = offline(0.1, trials=12, error_limit=0.01)
    assert reply['events'] == core['events']
    assert any('rolled back' in e and 'wf_relative raised' in e for e in reply['events'])
    assert reply['rms_error'] == pytest.approx(core['rms'], rel=1e-7)
    best = min(reply['rms_error'])
    assert rerun.rms_error <= 1.25 * best, (rerun.rms_error, reply['rms_error'])
    assert rerun.rms_error == pytest.approx(core['rerun'], rel=1e-7)
    assert np.max(np.abs(rerun.u)) <= config_from_dict(data)['controller']['u_max']
    print('nodes', reply['rms_error'], reply['events'], 'rerun', rerun.rms_error)
