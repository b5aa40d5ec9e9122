"""
The simulated inverse through the nodes: fitted on a friction stage, applied, relearned.

The three executables run as separate processes (lockstep) on a stage with 5 %
Coulomb friction and the default five-move training task. ``fit_wiener`` with
``fit.candidates`` [paper, coulomb, inverse] must choose ``inverse`` (fitted by
the closed loop's output error) and set ``feedforward.inverse`` simulated on
the controller with its gains; a trial must then run the feedforward the core
computes (:func:`~wirebonder_ff.core.feedforward_models.model_feedforward`),
track better than the coulomb rows, and ILC-BF mode ``model`` must relearn its
theta. A bad ``feedforward.inverse`` is refused with the reason.
"""

from node_client import config_dict, node_set, parameter_msg, write_config
import numpy as np
import pytest
from ros_harness import ros_context
from wirebonder_ff.core.feedforward import preview
from wirebonder_ff.core.feedforward_models import model_feedforward

pytestmark = [pytest.mark.ros, pytest.mark.slow]

# The default training task: NOILC reaches 1.4 x the noise floor in 15 trials on this stage
# (on a 3-move task 6 x in 20, and the inverse is not fitted before convergence).
TRAINING_TASK = {'task.distances': [0.01] * 5,
                 'task.accelerations': [20.0, 35.0, 50.0, 65.0, 80.0], 'task.dwell': 0.02,
                 'task.lead': 0.01, 'task.settle': 0.1}
PLANT = {'friction.coulomb': 3.6}
CANDIDATES = ['paper', 'coulomb', 'inverse']
FF = ['feedforward.mode', 'feedforward.bases', 'feedforward.theta', 'feedforward.nonlinearity',
      'feedforward.phi', 'feedforward.coulomb_velocity', 'feedforward.inverse',
      'feedforward.preview_samples', 'servo.delay_samples']


@pytest.mark.timeout(300)
def test_the_inverse_is_chosen_applied_and_relearned_on_a_friction_stage(tmp_path):
    data = config_dict(plant=PLANT, learner={'ilc.trials': 15, 'ilc_bf.trials': 2,
                                             'fit.grid_points': 8,
                                             'fit.candidates': CANDIDATES},
                       task=TRAINING_TASK)
    params = write_config(tmp_path / 'params.yaml', data)
    with ros_context() as ros:
        with node_set(ros, params) as (client, _):
            (result,) = client.set_parameters(
                'controller', [parameter_msg('feedforward.inverse', 'exact')])
            assert not result.successful and 'feedforward.inverse' in result.reason
            records = client.collect_records()
            ok, noilc = client.trigger('ilc_learner/run_ilc', timeout=180.0)
            assert ok, f'run_ilc failed: {noilc}\n{client.logs()}'
            ok, fit = client.trigger('ilc_learner/fit_wiener', timeout=120.0)
            assert ok, f'fit_wiener failed: {fit}\n{client.logs()}'
            assert fit['best_model'] == 'inverse', fit['model_choice']
            inverse = fit['models']['inverse']
            assert inverse['inverse'] == 'simulated'
            assert len(inverse['parameters']['theta']) == 3
            applied = client.get_parameters('controller', FF)
            assert applied['feedforward.inverse'] == 'simulated'
            assert applied['feedforward.theta'] == pytest.approx(
                inverse['parameters']['theta'], rel=1e-12)
            assert applied['feedforward.coulomb_velocity'] == pytest.approx(
                inverse['fitted_coulomb_velocity'], rel=1e-12)
            rec = client.run_trial(records)
            rec = client.run_trial(records)  # from the state its own trial leaves
            r = preview(rec.r, applied['servo.delay_samples'] +
                        applied['feedforward.preview_samples'])
            f, _ = model_feedforward(r, 5e-4, applied['feedforward.bases'],
                                     applied['feedforward.theta'], 'atanh',
                                     {'phi': applied['feedforward.phi']},
                                     applied['feedforward.coulomb_velocity'],
                                     inverse='simulated')
            assert np.allclose(rec.f, f, rtol=1e-12, atol=1e-12)
            simulated_rms = rec.rms_error

            # The coulomb rows of the same fit, set by hand: the inverse tracks better.
            rows = fit['models']['coulomb']
            client.set_ok('controller', {
                'feedforward.inverse': 'bases',
                'feedforward.theta': rows['parameters']['theta'],
                'feedforward.phi': rows['parameters']['phi'],
                'feedforward.coulomb_velocity': rows['fitted_coulomb_velocity']})
            client.run_trial(records)
            rows_rms = client.run_trial(records).rms_error
            # offline on the same plant: 2.2e-8 against 1.4e-7 m
            assert simulated_rms < 0.5 * rows_rms, (simulated_rms, rows_rms)

            # ILC-BF of the inverse, its phi fixed: the controller runs it again.
            client.set_ok('ilc_learner', {'ilc_bf.mode': 'model', 'ilc_bf.model': 'inverse'})
            ok, bf = client.trigger('ilc_learner/run_ilc_bf', timeout=60.0)
            assert ok, f'run_ilc_bf failed: {bf}\n{client.logs()}'
            assert bf['model'] == 'inverse' and len(bf['theta']) == 3
            final = client.get_parameters('controller', FF)
            assert final['feedforward.inverse'] == 'simulated'
            assert final['feedforward.theta'] == pytest.approx(bf['theta'], rel=1e-12)
