"""
learned_params.yaml through the nodes, and the learner's recording.

The controller started with ``--params-file <config> --params-file learned_params.yaml``
(rcl applies both, the later wins) holds the learned feedforward and runs its first
trial with it, at the root and in a namespace (fully qualified key). The learner
with ``recording.directory`` set records its trials as a bag and writes
learned_params.yaml after the fit.
"""

from node_client import config_dict, node_set, write_config
import numpy as np
import pytest
from ros_harness import ros_context
from wirebonder_ff.bag_reader import read_trial_records
from wirebonder_ff.core.feedforward import compute_feedforward, FeedforwardSpec
from wirebonder_ff.learned_params import (controller_key, read_learned_params,
                                          write_learned_params)

pytestmark = [pytest.mark.ros, pytest.mark.slow]

NAMES = ['feedforward.mode', 'feedforward.theta', 'feedforward.phi']


@pytest.mark.timeout(120)
@pytest.mark.parametrize('namespace', ['', '/axis_x'])
def test_controller_starts_with_the_learned_params_file(tmp_path, namespace):
    params = write_config(tmp_path / 'params.yaml', config_dict(),
                          node_key=(lambda k: f'{namespace}/{k}') if namespace else None)
    theta, phi = [0.1 / 3.0 + 0.1, 0.06 + 1e-9], 9.5 + 2.0 ** -20
    learned = write_learned_params(tmp_path / 'learned_params.yaml', 'wiener', theta, phi,
                                   controller_key(namespace))
    ros_args = ['--params-file', str(learned)]
    if namespace:
        ros_args += ['-r', f'__ns:={namespace}']
    with ros_context() as ros:
        with node_set(ros, params, executables=('plant_simulator', 'controller'),
                      ros_args=ros_args, namespace=namespace) as (client, _):
            got = client.get_parameters('controller', NAMES)
            assert got == {'feedforward.mode': 'wiener', 'feedforward.theta': theta,
                           'feedforward.phi': phi}, client.logs()
            # The model feedforward acts on the reference previewed by the loop delay.
            delay = client.get_parameters('controller', ['servo.delay_samples'])
            assert delay == {'servo.delay_samples': 2}  # the default: the preview is on
            records = client.collect_records()
            rec = client.run_trial(records)
            assert rec.meta['trial_id'] == 1 and rec.meta['feedforward'] == 'wiener'
            assert rec.meta['theta'] == theta and rec.meta['phi'] == phi
            f, _ = compute_feedforward(FeedforwardSpec('wiener', theta=tuple(theta), phi=phi),
                                       rec.r, 1.0 / 2000.0, delay['servo.delay_samples'])
            assert np.allclose(rec.f, f, rtol=1e-12, atol=0.0)
            assert np.max(np.abs(rec.f)) > 1.0  # the feedforward is really on


@pytest.mark.timeout(150)
def test_learner_records_its_trials_and_writes_learned_params(tmp_path):
    bags = tmp_path / 'bags'
    data = config_dict(learner={'ilc.trials': 3, 'recording.directory': str(bags),
                                'recording.servo_streams': True})
    params = write_config(tmp_path / 'params.yaml', data)
    state_dir = tmp_path / 'params_learner_state'
    with ros_context() as ros:
        with node_set(ros, params) as (client, _):
            ok, noilc = client.trigger('ilc_learner/run_ilc', timeout=120.0)
            assert ok, f'run_ilc failed: {noilc}\n{client.logs()}'
            ok, fit = client.trigger('ilc_learner/fit_wiener', timeout=60.0)
            assert ok, f'fit_wiener failed: {fit}\n{client.logs()}'
            applied = client.get_parameters('controller', NAMES)
    (bag,) = sorted(bags.iterdir())
    assert bag.name.endswith('_ilc_learner_run_ilc')
    records = read_trial_records(bag)
    assert [r.meta['trial_id'] for r in records] == [1, 2, 3]
    assert [float(f'{r.rms_error:.9g}') for r in records] == noilc['rms_error']
    key, values = read_learned_params(state_dir / 'learned_params.yaml')
    assert key == 'controller'
    assert values == applied
    assert values['feedforward.theta'] == fit['wiener']['theta']
