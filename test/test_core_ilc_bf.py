"""ILC with basis functions: the update, convergence to m/Kf, the paper's Fig. 7 effect."""

from dataclasses import replace
import functools
import math

from fixtures import small_config
import numpy as np
from numpy.testing import assert_allclose
import pytest
from wirebonder_ff.core.bases import feedforward_basis
from wirebonder_ff.core.config import config_from_dict
from wirebonder_ff.core.feedback import DiscreteFeedback
from wirebonder_ff.core.feedforward import FeedforwardSpec
from wirebonder_ff.core.ilc_bf import BasisIlc, run_ilc_bf
from wirebonder_ff.core.learning import FeedforwardLearner, LearningError
from wirebonder_ff.core.plant import HammersteinPlant
from wirebonder_ff.core.reference import task_reference, TaskSpec
from wirebonder_ff.core.sensitivity import ProcessSensitivity
from wirebonder_ff.core.servo import ServoController
from wirebonder_ff.core.simulated_backend import SimulationBackend
from wirebonder_ff.core.trials import ClosedLoop
from wirebonder_ff.core.wiener import WienerFit
from wirebonder_ff.oracles import lifted_sp

CONFIG = config_from_dict({})
TRUTH = CONFIG.plant                      # m 0.9 kg, Kf 15 N/A, d 3 N s/m, i_max 10 A
THETA_TRUE = np.array([TRUTH.damping / TRUTH.motor_constant,
                       TRUTH.mass / TRUTH.motor_constant])
TS = TRUTH.sample_time


def single_move(acceleration, distance=0.01):
    return task_reference(TaskSpec(distances=(distance,), accelerations=(acceleration,)), TS)


def closed_loop(params):
    controller = ServoController(DiscreteFeedback.from_gains(CONFIG.gains, TS), 12.0, 2e-3)
    return ClosedLoop(HammersteinPlant(params), controller, TS)


@functools.lru_cache(maxsize=None)
def nominal_sp():
    return ProcessSensitivity.from_models(CONFIG.nominal_model, CONFIG.gains)


def learn(params, sp, r, mode, trials=6, theta0=(0.0, 0.0), phi=TRUTH.i_max):
    loop = closed_loop(params)
    spec_phi = phi if mode == 'wiener' else 1.0

    def runner(theta):
        return loop.run(r, FeedforwardSpec(mode, theta=tuple(theta), phi=spec_phi))

    return run_ilc_bf(runner, sp, r, theta0, trials,
                      phi=phi if mode == 'wiener' else math.inf)


def test_linear_plant_exact_model_converges_to_the_truth():
    linear = replace(TRUTH, i_max=math.inf, noise_std=0.0, encoder_resolution=0.0)
    exact = ProcessSensitivity.from_models(linear, CONFIG.gains)
    r = single_move(50.0)
    res = learn(linear, exact, r, 'linear', trials=4)
    thetas = np.array(res.thetas)
    assert_allclose(thetas[0], [0.0, 0.0])
    # One Gauss-Newton step lands on the optimum (exact linear model): a few trials.
    for theta in thetas[1:]:
        assert theta[1] == pytest.approx(THETA_TRUE[1], rel=1e-4)
    assert res.theta[1] == pytest.approx(THETA_TRUE[1], rel=1e-4)
    assert res.theta[0] == pytest.approx(THETA_TRUE[0], rel=1e-2)
    assert res.rms_error[-1] < 1e-4 * res.rms_error[0]
    assert res.phi == math.inf


@pytest.fixture(scope='module')
def fig7():
    """theta2 learned per reference of rising peak acceleration, both parameterisations."""
    out = {}
    for acceleration in (20.0, 50.0, 80.0):
        r = single_move(acceleration)
        for mode in ('wiener', 'linear'):
            res = learn(TRUTH, nominal_sp(), r, mode, theta0=tuple(THETA_TRUE))
            out[mode, acceleration] = res
    return out


@pytest.mark.parametrize('acceleration', [20.0, 50.0, 80.0])
def test_wiener_ilc_bf_learns_the_mass_parameter(fig7, acceleration):
    res = fig7['wiener', acceleration]
    assert res.phi == TRUTH.i_max
    assert res.theta[1] == pytest.approx(THETA_TRUE[1], rel=5e-3)
    for theta in res.thetas:
        assert theta[1] == pytest.approx(THETA_TRUE[1], rel=5e-3)


def test_linear_ilc_bf_mass_parameter_grows_with_acceleration(fig7):
    """The paper's Fig. 7: a linear F absorbs the saturation into theta2."""
    accs = (20.0, 50.0, 80.0)
    lin = [fig7['linear', a].theta[1] for a in accs]
    wie = [fig7['wiener', a].theta[1] for a in accs]
    assert lin[0] < lin[1] < lin[2]
    assert lin[0] > THETA_TRUE[1]

    def spread(values):
        return (max(values) - min(values)) / np.mean(values)

    assert spread(lin) > 0.03
    assert spread(wie) < 5e-3
    assert spread(lin) >= 6.0 * spread(wie)
    # And the compensated feedforward tracks better on every reference.
    for a in accs:
        assert fig7['wiener', a].rms_error[-1] < 0.2 * fig7['linear', a].rms_error[-1]


def test_basis_ilc_update_is_the_regularised_least_squares_step():
    sp = nominal_sp()
    r = single_move(50.0)
    g = lifted_sp(sp, r.size)
    phi_cols = g @ feedforward_basis(r, TS).T            # SP_hat Psi, (N, 2)
    rng = np.random.default_rng(4)
    e = 1e-6 * rng.standard_normal(r.size)
    theta = np.array([0.1, 0.05])
    for w_relative, gain in ((0.0, 1.0), (1e-3, 0.5), (1e-8, 1.0)):
        learner = BasisIlc(sp, r, w_relative=w_relative, gain=gain)
        gram = phi_cols.T @ phi_cols
        w = w_relative * np.linalg.eigvalsh(gram)[-1]
        step = gain * np.linalg.solve(gram + w * np.eye(2), phi_cols.T @ e)
        assert_allclose(learner.update(theta, e), theta + step, rtol=1e-8)
    with pytest.raises(ValueError):
        learner.update(theta, e[:-1])
    bad = e.copy()
    bad[3] = np.nan
    with pytest.raises(ValueError):
        learner.update(theta, bad)


@pytest.mark.parametrize('kwargs,match', [
    ({'w_relative': -1.0}, 'w_relative'), ({'w_relative': math.inf}, 'w_relative'),
    ({'gain': 0.0}, 'gain'), ({'gain': 1.5}, 'gain'),
])
def test_basis_ilc_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        BasisIlc(nominal_sp(), single_move(50.0), **kwargs)


def test_learner_runs_ilc_bf_with_the_fitted_phi():
    cfg = small_config({'task.distances': [0.01], 'task.accelerations': [80.0]})
    backend = SimulationBackend(cfg)
    learner = FeedforwardLearner(cfg.nominal_model)
    with pytest.raises(LearningError, match='fit'):
        learner.run_ilc_bf(backend, 3, mode='wiener')
    start = THETA_TRUE * [0.9, 1.05]
    learner.wiener = WienerFit(theta=start, phi=TRUTH.i_max, cost=0.0, relative_cost=0.0)
    learner.linear = WienerFit(theta=start, phi=math.inf, cost=0.0, relative_cost=0.0)
    res = learner.run_ilc_bf(backend, 4, mode='wiener')
    assert res.phi == TRUTH.i_max
    assert len(res.thetas) == 4 and len(res.rms_error) == 4
    assert_allclose(res.thetas[0], start)
    assert res.theta[1] == pytest.approx(THETA_TRUE[1], rel=5e-3)
    assert learner.ilc_bf['wiener'] is res
    lin = learner.run_ilc_bf(backend, 4, mode='linear')
    assert lin.phi == math.inf
    assert lin.theta[1] > 1.03 * THETA_TRUE[1]      # 80 m/s^2: deep in saturation
    assert lin.rms_error[-1] > 5.0 * res.rms_error[-1]
