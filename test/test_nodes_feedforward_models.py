"""
Feedforward models through the nodes: fit_wiener fits fit.candidates and applies the best.

The three executables run as separate processes (lockstep) on a plant with Coulomb
friction and an algebraic saturation, which the paper's model cannot express, and a
short two-move training task. ``fit_wiener`` must reply every candidate and
``best_model``, and the controller must then hold all ``feedforward.*`` of that
model; a trial with it (and with a model set by hand) must use the feedforward
:func:`~wirebonder_ff.core.feedforward_models.model_feedforward` computes; ILC-BF
mode ``model`` relearns the theta of a model with three bases.
"""

from node_client import config_dict, node_set, write_config
import numpy as np
import pytest
from ros_harness import ros_context
from wirebonder_ff.core.feedforward import preview
from wirebonder_ff.core.feedforward_models import model_feedforward

pytestmark = [pytest.mark.ros, pytest.mark.slow]

TRAINING_TASK = {'task.distances': [0.01, 0.01], 'task.accelerations': [40.0, 80.0],
                 'task.dwell': 0.01, 'task.lead': 0.01, 'task.settle': 0.05}
PLANT = {'friction.coulomb': 2.0, 'saturation.shape': 'algebraic'}
CANDIDATES = ['paper', 'linear', 'coulomb_algebraic']
FF = ['feedforward.mode', 'feedforward.bases', 'feedforward.theta', 'feedforward.nonlinearity',
      'feedforward.phi', 'feedforward.knots', 'feedforward.log_slopes',
      'feedforward.coulomb_velocity', 'servo.delay_samples']


def _model_f(record, values, sample_time=5e-4):
    """Return the core's f of the controller's feedforward.* for the record's r."""
    name = values['feedforward.nonlinearity']
    params = {'phi': values['feedforward.phi']} if name != 'monotone' else \
        {'knots': values['feedforward.knots'], 'log_slopes': values['feedforward.log_slopes']}
    if values['feedforward.mode'] == 'linear':
        name, params = 'identity', {}
    r = preview(record.r, values['servo.delay_samples'])  # F(theta) acts on r previewed
    f, _ = model_feedforward(r, sample_time, values['feedforward.bases'],
                             values['feedforward.theta'], name, params,
                             values['feedforward.coulomb_velocity'])
    return f


@pytest.mark.timeout(200)
def test_fit_wiener_applies_the_best_model_and_trials_use_it(tmp_path):
    data = config_dict(plant=PLANT, learner={'ilc.trials': 6, 'ilc_bf.trials': 2,
                                             'fit.grid_points': 8,
                                             'fit.candidates': CANDIDATES},
                       task=TRAINING_TASK)
    params = write_config(tmp_path / 'params.yaml', data)
    with ros_context() as ros:
        with node_set(ros, params) as (client, _):
            records = client.collect_records()
            ok, noilc = client.trigger('ilc_learner/run_ilc', timeout=120.0)
            assert ok, f'run_ilc failed: {noilc}\n{client.logs()}'
            ok, fit = client.trigger('ilc_learner/fit_wiener', timeout=60.0)
            assert ok, f'fit_wiener failed: {fit}\n{client.logs()}'
            assert list(fit['models']) == CANDIDATES
            for name, model in fit['models'].items():
                assert model['cost'] > 0.0 and model['cv']['relative'] > 0.0, name
                assert len(model['parameters']['theta']) == len(model['bases']), name
                assert len(model['std']['theta']) == len(model['bases']), name
            best = fit['best_model']
            assert best in CANDIDATES and best != 'linear', fit['models']
            cv = {k: m['cv']['relative'] for k, m in fit['models'].items()}
            assert cv[best] <= 1.05 * min(cv.values()) + 1e-12, cv
            assert 'theta' in fit['wiener'] and 'phi' in fit['wiener']  # the paper's, kept

            # The controller holds the best model (the paper's fit if that is the best).
            applied = client.get_parameters('controller', FF)
            chosen = fit['models'][best]
            assert applied['feedforward.mode'] == 'wiener'
            assert applied['feedforward.bases'] == chosen['bases']
            assert applied['feedforward.nonlinearity'] == chosen['nonlinearity']
            expect = fit['wiener'] if best == 'paper' else chosen['parameters']
            assert applied['feedforward.theta'] == pytest.approx(expect['theta'], rel=1e-12)
            assert applied['feedforward.phi'] == pytest.approx(expect['phi'], rel=1e-12)
            rec = client.run_trial(records)
            assert np.allclose(rec.f, _model_f(rec, applied), rtol=1e-12, atol=1e-12)

            # A non-default model set by hand, in one atomic request.
            hand = {'feedforward.mode': 'wiener', 'feedforward.nonlinearity': 'monotone',
                    'feedforward.bases': ['velocity', 'acceleration', 'coulomb'],
                    'feedforward.theta': [0.2, 0.06, 0.1], 'feedforward.knots': [2.0, 4.0],
                    'feedforward.log_slopes': [0.05, 0.3]}
            (result,) = client.set_parameters('controller', hand, atomically=True)
            assert result.successful, result.reason
            rec = client.run_trial(records)
            values = client.get_parameters('controller', FF)
            assert np.max(np.abs(rec.f)) > 1.0
            assert np.allclose(rec.f, _model_f(rec, values), rtol=1e-12, atol=1e-12)

            # ILC-BF of the three-basis model, its algebraic h fixed.
            client.set_ok('ilc_learner', {'ilc_bf.mode': 'model',
                                          'ilc_bf.model': 'coulomb_algebraic'})
            ok, bf = client.trigger('ilc_learner/run_ilc_bf', timeout=60.0)
            assert ok, f'run_ilc_bf failed: {bf}\n{client.logs()}'
            assert bf['model'] == 'coulomb_algebraic' and len(bf['theta']) == 3
            assert bf['thetas'][0] == pytest.approx(
                fit['models']['coulomb_algebraic']['parameters']['theta'], rel=1e-9)
            final = client.get_parameters('controller', FF)
            assert final['feedforward.theta'] == pytest.approx(bf['theta'], rel=1e-12)
            assert final['feedforward.nonlinearity'] == 'algebraic'
