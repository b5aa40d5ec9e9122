"""
The ilc_learner node in the test process, with trials from the offline core.

:class:`~wirebonder_ff.nodes.ilc_learner.IlcLearnerNode` is built in the test's own rclpy
context and its trial backend replaced by :class:`CoreBackend` (the offline core's
closed loop, optionally marking samples as lost, and able to look at the state file the
way a ``kill -9`` at that moment would leave it). Its services are called as usual,
through a client, while the test spins both nodes. This shows, deterministically and
in about a second each, what through the three processes depends on timing: which trials
with lost samples are learned from (the ``events`` of the reply), what a kill in the
middle of a NOILC trial leaves on disk, a run_ilc in which no trial can be learned
from, a failed run_ilc's reply, and a state file that carries our format tag but a
malformed header.
"""

from node_client import NodeClient, SHORT_TASK
import numpy as np
import pytest
from rclpy.parameter import Parameter
from ros_harness import ros_context
from wirebonder_ff.core.config import config_from_dict
from wirebonder_ff.core.persistence import load_state, save_state
from wirebonder_ff.core.simulated_backend import SimulationBackend
from wirebonder_ff.nodes.ilc_learner import IlcLearnerNode

pytestmark = [pytest.mark.ros]


class CoreBackend:
    """
    Trial backend of the learner node run by the offline core (no controller needed).

    Parameters
    ----------
    lost_fraction : float or sequence of float
        Fraction of a trial's samples reported lost (``meta['lost']``, or the
        ``field`` given): the same for every trial, or one value per trial.
    on_trial : callable, optional
        ``on_trial(index)`` before each trial (0-based), e.g. to inspect the state file.
    controller : dict, optional
        Controller parameters of the core's closed loop besides the short task.
    plant : dict, optional
        Plant parameters of the core's closed loop.
    field : str
        ``lost`` or ``rejected`` (samples without a measurement), or ``late``
        (commands the plant did not apply: corrected for, not refused).

    """

    def __init__(self, lost_fraction=0.0, on_trial=None, controller=None, field='lost',
                 plant=None):
        self.core = SimulationBackend(config_from_dict(
            {'controller': {'ros__parameters': dict(SHORT_TASK, **(controller or {}))},
             'plant_simulator': {'ros__parameters': dict(plant or {})}}))
        self.sample_time = self.core.sample_time
        self.gains = self.core.gains
        self.settle_samples = self.core.settle_samples
        self.delay_samples = self.core.delay_samples
        self.lost_fraction = lost_fraction
        self.field = field
        self.on_trial = on_trial
        self.trials = 0
        self.specs = []
        self.bad_records = 0
        self.task_id = None

    def refresh(self):
        """Nothing to read: the core's configuration is fixed."""

    def set_parameters(self, values):
        """Accept what the learner applies to the controller."""
        self.applied = dict(values)

    def run(self, spec):
        """Run one trial in the core."""
        if self.on_trial is not None:
            self.on_trial(self.trials)
        lost = self.lost_fraction
        if not isinstance(lost, float):
            lost = lost[self.trials]
        self.trials += 1
        self.specs.append(spec)
        record = self.core.run(spec)
        record.meta[self.field] = int(lost * record.r.size)
        self.task_id = record.meta['task_id']
        return record


def learner_node(ros, tmp_path, backend=None, **params):
    """Build the learner node in the test's context (state under ``tmp_path``)."""
    overrides = [Parameter('state_dir', value=str(tmp_path / 'state'))] + \
        [Parameter(name.replace('__', '.'), value=value) for name, value in params.items()]
    node = IlcLearnerNode(context=ros.context, parameter_overrides=overrides)
    ros.nodes.append(node)  # spun by the client's spin_until, destroyed with the session
    if backend is not None:
        node.backend = backend
    return node


def test_a_kill_during_a_trial_keeps_the_previous_trials_update(tmp_path):
    snapshots = {}
    with ros_context() as ros:
        node = learner_node(ros, tmp_path, ilc__trials=3)

        def on_trial(index):
            # What a kill -9 during this trial leaves: the file as it is now.
            loaded = load_state(node.state_file)
            snapshots[index] = loaded

        node.backend = CoreBackend(on_trial=on_trial)
        client = NodeClient(ros)
        ok, reply = client.trigger('ilc_learner/run_ilc', timeout=60.0)
    assert ok, reply
    arrays, header = snapshots[1]  # during trial 2
    assert 'next_feedforward' in arrays, sorted(arrays)
    assert np.any(arrays['next_feedforward'])
    assert len(header['noilc_rms']) == 1, header['noilc_rms']


@pytest.mark.parametrize('field', ['lost', 'rejected'])
def test_trials_with_lost_samples_are_run_but_not_learned_from(tmp_path, field):
    with ros_context() as ros:
        backend = CoreBackend(lost_fraction=(0.0, 0.05, 0.05, 0.0), field=field)
        node = learner_node(ros, tmp_path, backend, ilc__trials=4)
        client = NodeClient(ros)
        ok, reply = client.trigger('ilc_learner/run_ilc', timeout=60.0)
    assert ok, reply
    assert len(reply['rms_error']) == 4
    events = reply['events']
    assert len(events) == 2 and all('not learned from' in e for e in events), events
    assert events[0].startswith('trial 2: 4.7 % rejected or lost') and \
        events[1].startswith('trial 3: '), events
    # The f of trial 2 is run again in trial 3 and in trial 4, then learned from.
    signals = [spec.signal for spec in backend.specs]
    assert backend.specs[0].mode == 'linear' and signals[1] == signals[2] == signals[3]
    assert len(node.learner.noilc_rms) == 4
    assert node.learner.feedforward.tolist() == list(signals[3])


def test_trials_with_late_commands_are_learned_from(tmp_path):
    # Late commands are corrected for with the model (u_applied), not refused.
    with ros_context() as ros:
        backend = CoreBackend(lost_fraction=(0.0, 0.05, 0.05, 0.0), field='late')
        node = learner_node(ros, tmp_path, backend, ilc__trials=4)
        client = NodeClient(ros)
        ok, reply = client.trigger('ilc_learner/run_ilc', timeout=60.0)
    assert ok, reply
    assert not [e for e in reply['events'] if 'not learned from' in e], reply['events']
    signals = [spec.signal for spec in backend.specs]
    assert len(set(signals[1:])) == 3, 'every trial was learned from'
    assert len(node.learner.noilc_rms) == 4


def test_run_ilc_with_no_trial_learned_from_replies_with_the_events(tmp_path):
    with ros_context() as ros:
        backend = CoreBackend(lost_fraction=0.05)
        learner_node(ros, tmp_path, backend, ilc__trials=2)
        client = NodeClient(ros)
        ok, reply = client.trigger('ilc_learner/run_ilc', timeout=60.0)
        assert ok, reply
        assert len(reply['events']) == 2, reply
        assert all('not learned from' in event for event in reply['events'])
        # And the node still answers.
        ok, reply = client.trigger('ilc_learner/reset', timeout=10.0)
        assert ok, reply


def test_a_state_file_with_our_tag_but_a_malformed_header_is_moved_aside(tmp_path):
    path = tmp_path / 'state' / 'learner_state.npz'
    save_state(path, {}, {'ilc_bf': [1, 2]})
    with ros_context() as ros:
        node = learner_node(ros, tmp_path)
        assert 'state file refused' in node.last_error
        assert not path.exists()
        assert list(path.parent.glob('learner_state.npz.corrupt-*'))


def test_a_failed_run_ilc_reports_its_trials_and_events(tmp_path):
    with ros_context() as ros:
        loop = {'servo.delay_samples': 0}  # as test_faults_divergence (its docstring)
        backend = CoreBackend(controller={'error_limit': 0.01, **loop}, plant=loop)
        node = learner_node(ros, tmp_path, backend, ilc__trials=12, ilc__initial='zero',
                            model__mass=4.0 * 0.93)  # diverges (test_faults_divergence)
        client = NodeClient(ros)
        ok, reply = client.trigger('ilc_learner/run_ilc', timeout=60.0)
    assert not ok and 'NOILC diverges' in reply['error'], reply
    assert len(node.learner.events) == 3  # the learner knows ...
    assert len(reply.get('events', [])) == 3, reply  # ... the reply does not say
    assert len(reply.get('rms_error', [])) == 12, reply
