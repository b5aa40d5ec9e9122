"""
Test fixtures: small configurations, the noise floor and shared closed-loop learning runs.

The dense oracles the tests compare against (lifted operators, plain-loop
solutions) are in :mod:`wirebonder_ff.oracles`.
"""

import math

import numpy as np

from wirebonder_ff.core.config import config_from_dict
from wirebonder_ff.core.feedback import DiscreteFeedback
from wirebonder_ff.core.learning import FeedforwardLearner
from wirebonder_ff.core.plant import HammersteinPlant
from wirebonder_ff.core.plant_parameters import PlantParameters
from wirebonder_ff.core.servo import ServoController
from wirebonder_ff.core.simulated_backend import SimulationBackend
from wirebonder_ff.core.trials import CommandDelay, run_trial

__all__ = ['small_config', 'noise_floor', 'TWO_MOVES', 'shared_learner', 'learning_case']


def small_config(controller=None, plant=None, learner=None):
    """Build a validated Config from flat per-node overrides (ros__parameters form)."""
    data = {}
    for node, values in (('controller', controller), ('plant_simulator', plant),
                         ('ilc_learner', learner)):
        if values:
            data[node] = {'ros__parameters': dict(values)}
    return config_from_dict(data)


def noise_floor(config, seed=12345, samples=None):
    """
    Rms error of a trial with ``r = 0`` and ``f = 0`` on a fresh plant with another seed.

    This is the noise-induced error ``S v`` (plus quantisation) of the loop.
    """
    plant_params = config.plant
    params = PlantParameters(**{**plant_params.__dict__, 'seed': seed})
    ts = params.sample_time
    c = config['controller']
    controller = ServoController(DiscreteFeedback.from_gains(config.gains, ts), c['u_max'],
                                 math.inf)
    n = samples or int(math.ceil(config.task.duration() / ts)) + 1
    rec = run_trial(HammersteinPlant(params), controller, np.zeros(n), np.zeros(n),
                    delay=CommandDelay(c['servo.delay_samples']))
    return rec.rms_error


# --- Closed-loop learning runs shared by the NOILC and robustness tests --------------

#: The training task of the closed-loop tests: two moves, the second one at the
#: default task's highest peak acceleration.
TWO_MOVES = {'task.distances': [0.01, 0.01], 'task.accelerations': [30.0, 80.0]}

_LEARNERS = {}


def shared_learner(nominal_model, wf_relative=1e-6, **kwargs):
    """
    Return one FeedforwardLearner per nominal model, reset, so its solver is built once.

    The solver of the default weights takes seconds to build (its Riccati tail
    is ~5e5 samples long); every run on the same nominal model reuses it.
    """
    key = (nominal_model, wf_relative)
    if key not in _LEARNERS:
        _LEARNERS[key] = FeedforwardLearner(nominal_model, wf_relative=wf_relative)
    learner = _LEARNERS[key]
    learner.reset()
    defaults = {'divergence_factor': 2.0, 'max_rollbacks': 3, 'initial': 'nominal',
                'noise_gain': True, 'saturation_model': True}
    for name, value in {**defaults, **kwargs}.items():
        setattr(learner, name, value)
    return learner


def learning_case(mass=1.0, motor_constant=1.0, i_max=10.0, noise_std=2e-8,
                  mass_error=None, error_limit=2e-3, trials=10, fit=True, guard=True,
                  delay_samples=None, initial='nominal', saturation_model=True):
    """
    NOILC (and the Wiener fit) on the two-move task for one variation of the plant.

    Parameters
    ----------
    mass, motor_constant : float
        Truth relative to the default plant (0.9 kg, 15 N/A).
    i_max, noise_std : float
        Truth [A], [m].
    mass_error : float or None
        Nominal mass relative error; None keeps the default model's errors
        (+3.3 % mass, -2.7 % motor constant, damping 2.5 instead of 3).
    error_limit : float
        Controller abort limit [m].
    trials : int
        NOILC trials.
    fit : bool
        Run the control-relevant fit on the result.
    guard : bool
        Keep the learner's divergence guard (rollback); False disables it.
    delay_samples : int or None
        The loop delay ``servo.delay_samples``; None keeps the default.
    initial : str
        ``ilc.initial`` of the learner: ``nominal`` or ``zero`` (feedback only).
    saturation_model : bool
        ``ilc.saturation_model`` of the learner (NOILC through the fitted slope).

    Returns
    -------
    dict
        ``ratio`` (rms / noise floor per trial), ``rms``, ``floor``, ``depth``
        (peak x / i_max of the last trial's command), ``peak_f`` (learned f),
        ``saturated`` (samples at u_max in the last trial), ``events``; with
        ``fit``: ``phi`` and ``theta2`` relative to the truth, ``phi_std``
        (relative), ``phi_over_peak``, ``linear_theta2`` (relative), ``clipped``.

    """
    m, kf = 0.9 * mass, 15.0 * motor_constant
    plant = {'mass': m, 'motor_constant': kf, 'i_max': i_max, 'noise_std': noise_std}
    # Written so that the default case gives exactly the default nominal model (and
    # shares its learner with the other tests).
    model_mass = 0.93 * mass if mass_error is None else m * (1.0 + mass_error)
    learner_params = {'model.mass': model_mass, 'model.motor_constant': 14.6 * motor_constant,
                      'model.damping': 2.5}
    loop = {} if delay_samples is None else {'servo.delay_samples': delay_samples}
    cfg = small_config(dict(TWO_MOVES, error_limit=error_limit, **loop), dict(plant, **loop),
                       learner_params)
    backend = SimulationBackend(cfg)
    learner = shared_learner(cfg.nominal_model, initial=initial,
                             saturation_model=saturation_model,
                             **({} if guard else {'divergence_factor': math.inf}))
    last = {}
    rms = learner.run_ilc(backend, trials, progress=lambda j, rec: last.update(rec=rec))
    floor = noise_floor(cfg)
    f = learner.feedforward
    out = {'rms': rms, 'floor': floor,
           'ratio': [r / floor for r in rms] if floor > 0.0 else None,
           'peak_f': float(np.max(np.abs(f))),
           'depth': float(np.max(np.abs(np.tanh(last['rec'].u / i_max)))),
           'saturated': int(last['rec'].meta.get('saturated', 0)),
           'events': list(learner.events)}
    if fit:
        truth_theta2 = m / kf
        w = learner.fit(backend.sample_time, backend.gains, backend.delay_samples)
        out.update(phi=w.phi / i_max, theta2=float(w.theta[1]) / truth_theta2,
                   phi_std=w.std.get('phi', math.nan) / w.phi,
                   phi_over_peak=w.phi / out['peak_f'], clipped=w.clipped,
                   linear_theta2=float(learner.linear.theta[1]) / truth_theta2)
    return out
