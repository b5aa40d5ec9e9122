"""
The safe abort: what a trial beyond ``error_limit`` leaves behind (core closed loop).

The core's closed loop runs the same per-sample code as the controller node in lockstep
(:class:`~wirebonder_ff.core.simulation.ServoController`; the node-set trials equal the
core's, see test_nodes_lockstep.py). A feedforward pulse of u_max for 30 ms throws the
stage off its reference: the trial aborts, its command stays within u_max and ramps to
zero. What follows is the bug recorded below: in lockstep nothing runs between trials,
so the next trial starts wherever the stage coasted to.
"""

from node_client import config_dict
import numpy as np
import pytest
from wirebonder_ff.core.config import config_from_dict
from wirebonder_ff.core.learning import SimulationBackend
from wirebonder_ff.core.simulation import FeedforwardSpec


def _aborted_backend():
    """Return a backend after one normal trial and one aborted by a u_max pulse, and it."""
    config = config_from_dict(config_dict())
    backend = SimulationBackend(config)
    backend.run(FeedforwardSpec('none'))
    n = backend.reference.size
    u_max = config['controller']['u_max']
    pulse = np.where(np.arange(n) < 60, u_max, 0.0)
    aborted = backend.run(FeedforwardSpec('ilc', signal=tuple(pulse)))
    return config, backend, aborted


def test_an_aborted_trial_limits_and_ramps_its_command():
    config, backend, aborted = _aborted_backend()
    c = config['controller']
    assert aborted.meta['aborted'] and 'error_limit' in aborted.meta['abort_reason']
    k = aborted.meta['samples_run']
    assert abs(aborted.e[k - 1]) > c['error_limit']
    assert np.max(np.abs(aborted.u)) <= c['u_max']
    # After the record ends, the command ramps linearly to zero (40 samples).
    controller = backend.loop.controller
    assert not controller.active and controller.last_command == 0.0


@pytest.mark.xfail(strict=True, reason=(
    'controller / core ServoController: after an aborted trial nothing brings the stage '
    'back (lockstep answers no sample between trials); the next trial starts 3.5 mm off '
    'its reference, aborts at its first sample with a command of u_max, and its abort '
    'ramp (40 samples from u_max, open loop) throws the stage further: -20 mm, -32 mm, '
    '... after each start_trial. Same through the nodes (lockstep): y0 3.5 mm, -20 mm, '
    '-32 mm, -9.7 mm, every trial aborted after 1 sample with max|u| = 12 A'))
def test_after_an_abort_the_next_trials_do_not_throw_the_stage_away():
    config, backend, _ = _aborted_backend()
    distance = max(config.task.distances)
    starts = []
    for _ in range(3):
        record = backend.run(FeedforwardSpec('none'))
        starts.append(float(record.y[0]))
    assert all(-distance <= y <= 2.0 * distance for y in starts), starts
