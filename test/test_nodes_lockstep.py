"""
Lockstep agreement: trials through the node set equal the offline core's trials.

The plant, controller and learner run as separate processes (and as ``bringup``, one
process) from the install tree; the test sets the controller's feedforward through
``/controller/set_parameters``, calls ``/controller/start_trial`` and decodes
``trial/record``. The same sequence run by
:class:`wirebonder_ff.core.learning.SimulationBackend` on the same configuration must
give the same records (the lockstep plant is deterministic for a seed).
"""

from node_client import assert_records_agree, config_dict, node_set, write_config
import numpy as np
import pytest
from ros_harness import ros_context
from wirebonder_ff.core.config import config_from_dict, task_from
from wirebonder_ff.core.feedforward import FeedforwardSpec
from wirebonder_ff.core.simulated_backend import SimulationBackend

pytestmark = [pytest.mark.ros, pytest.mark.slow]

THETA = [0.2, 0.06]  # close to the truth d/Kf, m/Kf of the default plant


def _sequence(n_samples):
    """Feedforward settings of the trials, in order: (parameters, spec)."""
    rng = np.random.default_rng(7)
    signal = list(0.5 * np.sin(np.linspace(0.0, 6.0, n_samples)) +
                  1e-3 * rng.standard_normal(n_samples))
    return [
        ({'feedforward.mode': 'none'}, FeedforwardSpec('none')),
        ({'feedforward.mode': 'linear', 'feedforward.theta': THETA},
         FeedforwardSpec('linear', theta=THETA)),
        ({'feedforward.mode': 'wiener', 'feedforward.theta': THETA, 'feedforward.phi': 7.5},
         FeedforwardSpec('wiener', theta=THETA, phi=7.5)),
        # The signal first (mode ilc with a signal of the wrong length runs no trial).
        ({'feedforward.signal': signal, 'feedforward.mode': 'ilc'},
         FeedforwardSpec('ilc', signal=tuple(signal))),
        # A new task (and so a new reference) at the next trial boundary.
        ({'feedforward.mode': 'linear', 'feedforward.theta': [0.0, 0.03],
          'task.accelerations': [40.0]},
         FeedforwardSpec('linear', theta=(0.0, 0.03))),
        ({'feedforward.mode': 'none'}, FeedforwardSpec('none')),
    ]


def _config():
    # Larger accelerations than the short task: the Wiener feedforward and the plant
    # saturation matter. seed != default, so the file is what the plant uses.
    return config_dict(plant={'seed': 11},
                       controller={'task.distances': [0.01], 'task.accelerations': [70.0]})


@pytest.mark.timeout(150)
@pytest.mark.parametrize('executables', [('plant_simulator', 'controller', 'ilc_learner'),
                                         ('bringup',)], ids=['three_processes', 'bringup'])
def test_lockstep_trials_equal_offline_core(tmp_path, executables):
    data = _config()
    params = write_config(tmp_path / 'params.yaml', data)
    backend = SimulationBackend(config_from_dict(data))
    n = backend.reference.size
    sequence = _sequence(n)
    expected = []
    for values, spec in sequence:
        if 'task.accelerations' in values:
            backend.set_task(task_from(dict(backend.config['controller'], **values)))
        expected.append(backend.run(spec))
    with ros_context() as ros:
        with node_set(ros, params, executables) as (client, _):
            records = client.collect_records()
            got = []
            for values, _ in sequence:
                client.set_ok('controller', values)
                got.append(client.run_trial(records))
            current = client.get_parameters('controller', ['feedforward.mode',
                                                           'feedforward.signal'])
    assert current['feedforward.mode'] == 'none'
    assert len(current['feedforward.signal']) == n
    assert got[-1].signals.shape[1] != n  # the task change took effect
    identical = 0
    for j, (rec, ref) in enumerate(zip(got, expected)):
        assert rec.meta['trial_id'] == j + 1
        assert rec.meta['feedforward'] == sequence[j][1].mode
        assert rec.meta['task_id'] == ref.meta['task_id']
        assert_records_agree(rec, ref, 1e-9, what=f'trial {j + 1} ({rec.meta["feedforward"]})')
        identical += bool(np.array_equal(rec.signals, ref.signals))
    # Not only the reference: the trials differ from each other (feedforward matters),
    # and the plant state carries over (the two 'none' trials are not identical).
    assert not np.allclose(got[0].e, got[1].e)
    assert not np.array_equal(got[0].y, got[-1].y)
    assert np.max(np.abs(got[2].f)) > 0.5 and got[2].meta['clipped'] == 0
    print(f'{executables}: {identical}/{len(got)} records bit-identical to the core')
