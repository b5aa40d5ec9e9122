"""
Learning through the services: NOILC, the Wiener fit, ILC-BF, and wrong-state calls.

The three executables run as separate processes on the default plant with a short
training task; everything goes through ``/ilc_learner/*`` (std_srvs/Trigger, YAML
replies) and the controller's parameter services.
"""

import math

from node_client import config_dict, node_set, write_config
import pytest
from ros_harness import ros_context
from std_msgs.msg import String
from wirebonder_ff.core.parameter_table import node_defaults

pytestmark = [pytest.mark.ros, pytest.mark.slow]

# Two moves with rising peak accelerations (the larger one well into saturation):
# about 440 samples at 2 kHz.
TRAINING_TASK = {'task.distances': [0.01, 0.01], 'task.accelerations': [40.0, 80.0],
                 'task.dwell': 0.01, 'task.lead': 0.01, 'task.settle': 0.05}


@pytest.mark.timeout(170)
def test_run_ilc_fit_wiener_run_ilc_bf_recover_the_plant(tmp_path):
    plant = node_defaults('plant_simulator')  # the default plant: the file leaves it alone
    data = config_dict(learner={'ilc.trials': 8, 'ilc_bf.trials': 3}, task=TRAINING_TASK)
    params = write_config(tmp_path / 'params.yaml', data)
    with ros_context() as ros:
        with node_set(ros, params) as (client, _):
            ok, noilc = client.trigger('ilc_learner/run_ilc', timeout=120.0)
            assert ok, f'run_ilc failed: {noilc}\n{client.logs()}'
            assert noilc['trials'] == 8 and len(noilc['rms_error']) == 8
            assert noilc['rms_error'][-1] < 0.01 * noilc['rms_error'][0], noilc
            # What NOILC learned through (docs/contracts.md): the tanh's slope at the peak
            # command (sech^2 of u / i_max; the fit is within a few % of it), no friction.
            slope = noilc['saturation_slope']
            assert slope['significant'], noilc
            truth = 1.0 / math.cosh(slope['peak_command'] / plant['i_max']) ** 2
            assert slope['least_slope'] == pytest.approx(truth, abs=0.03), noilc
            assert noilc['friction'] is not None and not noilc['friction']['significant']

            ok, fit = client.trigger('ilc_learner/fit_wiener', timeout=60.0)
            assert ok, f'fit_wiener failed: {fit}\n{client.logs()}'
            phi, theta = fit['wiener']['phi'], fit['wiener']['theta']
            assert abs(phi - plant['i_max']) <= 0.03 * plant['i_max'], fit
            mass_parameter = plant['mass'] / plant['motor_constant']
            assert abs(theta[1] - mass_parameter) <= 0.01 * mass_parameter, fit
            assert fit['applied'] is True
            assert fit['linear']['phi'] is None and len(fit['linear']['theta']) == 2

            # `ros2 param get /controller ...`: the best model by cross-validation was
            # applied; the paper's class applies the paper's fit (the one reported as
            # `wiener`), any other class its own fit.
            applied = client.get_parameters('controller', ['feedforward.mode',
                                                           'feedforward.phi',
                                                           'feedforward.theta',
                                                           'feedforward.bases'])
            best = fit['models'][fit['best_model']]
            chosen = fit['wiener'] if best['bases'] == ['velocity', 'acceleration'] and \
                best['nonlinearity'] == 'atanh' else best['parameters']
            assert applied['feedforward.mode'] == 'wiener'
            assert applied['feedforward.bases'] == best['bases'], fit['best_model']
            assert applied['feedforward.phi'] == pytest.approx(chosen['phi'], rel=1e-12)
            assert applied['feedforward.theta'] == pytest.approx(chosen['theta'], rel=1e-12)

            print('run_ilc', noilc['seconds'], 'fit', fit['seconds'], fit['wiener']['seconds'])
            ok, bf = client.trigger('ilc_learner/run_ilc_bf', timeout=60.0)
            assert ok, f'run_ilc_bf failed: {bf}\n{client.logs()}'
            assert bf['mode'] == 'wiener' and bf['phi'] == pytest.approx(phi, rel=1e-12)
            assert len(bf['thetas']) == 3 and all(len(t) == 2 for t in bf['thetas'])
            assert len(bf['rms_error']) == 3
            assert bf['thetas'][0] == pytest.approx(theta, rel=1e-9)
            assert abs(bf['theta'][1] - mass_parameter) <= 0.01 * mass_parameter, bf
            print('run_ilc_bf', bf['seconds'])
            final = client.get_parameters('controller', ['feedforward.theta'])
            assert final['feedforward.theta'] == pytest.approx(bf['theta'], rel=1e-12)


@pytest.mark.timeout(120)
def test_wrong_state_calls_are_refused_with_a_reason(tmp_path):
    # A longer settle makes one trial take about a second in lockstep.
    task = dict(TRAINING_TASK, **{'task.distances': [0.01], 'task.accelerations': [50.0],
                                  'task.settle': 0.3})
    data = config_dict(learner={'ilc.trials': 3}, task=task)
    params = write_config(tmp_path / 'params.yaml', data)
    with ros_context() as ros:
        with node_set(ros, params) as (client, _):
            # Nothing learned yet.
            ok, reply = client.trigger('ilc_learner/fit_wiener')
            assert not ok and 'run_ilc' in reply['error'], reply
            ok, reply = client.trigger('ilc_learner/run_ilc_bf')
            assert not ok and 'fit' in reply['error'], reply
            ok, reply = client.trigger('ilc_learner/reset')
            assert ok and reply['reset'] is True, reply
            if 'state_file' in reply:  # the learner persists under the test's folder
                assert reply['state_file'].startswith(str(tmp_path)), reply

            # start_trial while a trial runs.
            records = client.collect_records()
            ok, first = client.trigger('controller/start_trial')
            assert ok, first
            ok, second = client.trigger('controller/start_trial')
            assert not ok and 'running' in second['error'], second
            assert second['trial_id'] == first['trial_id']
            assert client.spin_until(lambda: len(records) == 1, 30.0), client.logs()
            assert records[0].meta['trial_id'] == first['trial_id']

            # A second learning call while run_ilc runs.
            progress = client.collect(String, 'ilc_learner/progress')
            running = client.trigger_async('ilc_learner/run_ilc')
            assert client.spin_until(lambda: running.done() or len(records) >= 2, 30.0)
            assert not running.done(), 'run_ilc returned before its first trial ended'
            for service in ('run_ilc', 'fit_wiener', 'run_ilc_bf', 'reset'):
                ok, reply = client.trigger(f'ilc_learner/{service}', timeout=10.0)
                assert not ok and 'busy' in reply['error'], (service, reply)
            response = client.result(running, timeout=60.0, what='run_ilc')
            assert response.success, response.message
            assert len(progress) >= 1
            # Idle again: the learned data is there, so the fit now runs.
            ok, reply = client.trigger('ilc_learner/fit_wiener')
            assert ok, reply
