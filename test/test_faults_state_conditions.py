"""
The learner node loads a state learned under another nominal model: it says so, keeps the fit.

The node runs in the test process with the offline core as its trial backend
(:mod:`test_faults_learner_node`). A first node learns and fits; a second one, with
another ``model.mass``, loads the state file: it logs WARN, reports the differences
on ``/diagnostics`` (``state_check``) and in the reply of its next call, and keeps
only what still holds (the fit, not the NOILC signal).
"""

from node_client import NodeClient
import pytest
from ros_harness import ros_context
from test_faults_learner_node import CoreBackend, learner_node

pytestmark = [pytest.mark.ros]


class Backend(CoreBackend):
    """CoreBackend that also tells the controller's task, as ControllerBackend does."""

    def current_task_id(self):
        """Return the id of the core's task."""
        return self.core.task.task_id


def test_a_state_of_another_model_is_reported_and_only_the_fit_kept(tmp_path):
    with ros_context() as ros:
        node = learner_node(ros, tmp_path, Backend(), ilc__trials=2)
        client = NodeClient(ros)
        ok, reply = client.trigger('ilc_learner/run_ilc', timeout=60.0)
        assert ok, reply
        ok, fitted = client.trigger('ilc_learner/fit_wiener', timeout=60.0)
        assert ok, fitted
        assert 'state_check' not in fitted  # learned here: nothing to report
        mass = node.values['model.mass']
    with ros_context() as ros:
        node = learner_node(ros, tmp_path, Backend(), model__mass=1.5 * mass)
        assert node.state_check and 'learned under model' in node.state_check[0]
        assert node.learner.feedforward is None and node.learner.wiener is not None
        client = NodeClient(ros)
        ok, reply = client.trigger('ilc_learner/fit_wiener', timeout=60.0)
        assert not ok and 'call run_ilc first' in reply['error'], reply
        lines = reply['state_check']
        assert any(line.startswith('noilc: dropped') for line in lines), lines
        assert any(line.startswith('fit: kept') for line in lines), lines
        ok, again = client.trigger('ilc_learner/run_ilc', timeout=60.0)
        assert ok and 'state_check' not in again, again  # reported once
    assert list(node.learner.wiener.theta) == fitted['wiener']['theta']
