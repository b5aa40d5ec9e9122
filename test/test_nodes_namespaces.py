"""
Two node sets in two namespaces on one domain: one per axis, no crosstalk.

Both sets are started with ``-r __ns:=/axis_x`` and ``-r __ns:=/axis_y``. rcl matches a
params file's node keys against the node's fully qualified name: a plain ``controller:``
key applies only to ``/controller``, so the shared file here uses the wildcard key
``/**:`` (every node) and fully qualified keys (``/axis_y/plant_simulator``), and the
plant seed of one axis comes from ``-p seed:=...`` on its command line.
"""

from node_client import node_set, SHORT_TASK, write_config
import numpy as np
import pytest
from ros_harness import ros_context
from wirebonder_ff.core.parameter_table import node_defaults

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def _params_file(tmp_path):
    """
    One file for both axes: shared values under ``/**``, per-axis ones qualified.

    Nodes ignore overrides of parameters they do not declare, so the task (a
    controller parameter) and ``ilc.trials`` can go to every node.
    """
    shared = dict(SHORT_TASK, **{'ilc.trials': 2})
    data = {'/**': {'ros__parameters': shared}}
    for axis in ('axis_x', 'axis_y'):
        data[f'/{axis}/ilc_learner'] = {'ros__parameters': {
            'state_dir': str(tmp_path / f'{axis}_learner_state')}}
    data['/axis_y/plant_simulator'] = {'ros__parameters': {'noise_std': 5e-8}}
    return write_config(tmp_path / 'params.yaml', data)


@pytest.mark.timeout(150)
def test_two_namespaces_run_side_by_side_without_crosstalk(tmp_path):
    params = _params_file(tmp_path)
    with ros_context() as ros:
        with node_set(ros, params, ros_args=['-r', '__ns:=/axis_x', '-p', 'seed:=3'],
                      namespace='/axis_x') as (x, _), \
                node_set(ros, params, ros_args=['-r', '__ns:=/axis_y', '-p', 'seed:=4'],
                         namespace='/axis_y') as (y, _):
            x.procs, y.procs = x.procs + y.procs, y.procs + x.procs
            root = x.collect_records('/trial/record')
            x_records, y_records = x.collect_records(), y.collect_records()
            seeds = (x.get_parameters('plant_simulator', ['seed', 'noise_std']),
                     y.get_parameters('plant_simulator', ['seed', 'noise_std']))
            assert seeds[0] == {'seed': 3, 'noise_std': node_defaults('plant_simulator')[
                'noise_std']}
            assert seeds[1] == {'seed': 4, 'noise_std': 5e-8}
            # The params file reached the namespaced nodes (wildcard and qualified keys).
            for axis in (x, y):
                task = axis.get_parameters('controller', ['task.settle', 'task.dwell'])
                assert task == {'task.settle': 0.05, 'task.dwell': 0.01}
                assert axis.get_parameters('ilc_learner', ['ilc.trials']) == \
                    {'ilc.trials': 2}

            first_x = x.run_trial(x_records)
            first_y = y.run_trial(y_records)
            # NOILC on x while y runs a trial of its own.
            learning = x.trigger_async('ilc_learner/run_ilc')
            second_y = y.run_trial(y_records)
            response = x.result(learning, timeout=60.0, what='/axis_x run_ilc')
            assert response.success, response.message
            x.spin_for(0.5)
    # Trial ids count per axis: x ran 1 + 2 (NOILC), y ran 2.
    assert [r.meta['trial_id'] for r in x_records] == [1, 2, 3]
    assert [r.meta['trial_id'] for r in y_records] == [1, 2]
    assert root == []
    # Same task, same reference; different plants (seed, noise), different records.
    assert np.array_equal(first_x.r, first_y.r)
    assert not np.allclose(first_x.y, first_y.y, rtol=0, atol=1e-12)
    # y's trials did not reach x's learner: its records are x's own (NOILC's first
    # trial runs the nominal linear feedforward, ilc.initial nominal, then ilc mode).
    assert [r.meta['feedforward'] for r in x_records] == ['none', 'linear', 'ilc']
    assert [r.meta['feedforward'] for r in y_records] == ['none', 'none']
    assert second_y.meta['trial_id'] == 2
