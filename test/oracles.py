"""
Test-only oracles: dense lifted operators and plain-loop reference implementations.

Nothing here is used by the package. The lifted (N x N) matrices are built from
Markov parameters computed by iterating the state-space model directly, so they
share no code with the sosfilt-based operators of the core.
"""

import math

import numpy as np
from scipy.linalg import toeplitz

from wirebonder_ff.core.config import config_from_dict
from wirebonder_ff.core.feedback import DiscreteFeedback
from wirebonder_ff.core.learning import FeedforwardLearner, SimulationBackend
from wirebonder_ff.core.plant import HammersteinPlant, PlantParameters
from wirebonder_ff.core.simulation import run_trial, ServoController

__all__ = ['markov_parameters', 'lifted', 'lifted_sp', 'end_weights', 'dense_noilc',
           'lq_tracking_loop', 'plain_scan', 'small_config', 'noise_floor', 'TWO_MOVES',
           'shared_learner', 'learning_case']


def markov_parameters(a, b, c, d, n):
    """Return ``h(0) = D``, ``h(k) = C A^(k-1) B`` for k = 1 .. n-1, by iteration."""
    a = np.atleast_2d(np.asarray(a, dtype=float))
    x = np.asarray(b, dtype=float).reshape(-1)
    c = np.asarray(c, dtype=float).reshape(-1)
    h = np.empty(n)
    h[0] = float(np.asarray(d, dtype=float).reshape(-1)[0])
    for k in range(1, n):
        h[k] = c @ x
        x = a @ x
    return h


def lifted(h):
    """Lower-triangular Toeplitz convolution matrix of eq. 1 from ``h(0 .. N-1)``."""
    return toeplitz(h, np.zeros(len(h)))


def lifted_sp(sp, n):
    """Lifted matrix of an operator with state-space attributes ``a, b, c, d``."""
    return lifted(markov_parameters(sp.a, sp.b, sp.c, sp.d, n))


def end_weights(n, end_samples, end_weight, ramp=0):
    """
    Return the NOILC weight profile ``w_k`` of a trial of ``n`` samples.

    ``w_k = 1`` before the last ``end_samples`` samples; in them ``end_weight``,
    except that over the first ``ramp`` samples of the window it rises
    geometrically, ``end_weight ** (j / ramp)`` for j = 1 .. ramp.
    """
    w = np.ones(n)
    m = min(end_samples, n)
    if m:
        window = np.full(end_samples, float(end_weight))
        if ramp:
            window[:ramp] = end_weight ** (np.arange(1, ramp + 1) / ramp)
        w[n - m:] = window[end_samples - m:]
    return w


def dense_noilc(g, b, wf, we, w, gram=None):
    """
    ``f = (we G^T G + wf diag(w))^-1 we G^T b`` (normal equations, rescaled).

    ``gram`` may pass a precomputed ``G^T G`` (the same for every weight).
    """
    scale = np.max(np.abs(g)) or 1.0  # any scale of G keeps the numbers O(1)
    gs = g / scale
    gram = gs.T @ gs if gram is None else gram / scale ** 2
    lhs = we * gram + (wf / scale ** 2) * np.diag(w)
    rhs = we * gs.T @ (b / scale)
    return np.linalg.solve(lhs, rhs)


def lq_tracking_loop(a, b, c, d, target, lam):
    """
    Finite-horizon LQ tracking by the textbook recursions, one plain loop per sweep.

    Minimises ``sum_k (target_k - C x_k - D f_k)^2 + lam_k f_k^2`` subject to
    ``x_(k+1) = A x_k + B f_k``, ``x_0 = 0``: backward Riccati recursion from
    ``P_N = 0`` with time-varying gains, costate sweep from ``s_N = 0``, then the
    forward state sweep. O(N) time, O(N n) memory.
    """
    a = np.atleast_2d(np.asarray(a, dtype=float))
    bv = np.asarray(b, dtype=float).reshape(-1)
    cv = np.asarray(c, dtype=float).reshape(-1)
    dv = float(np.asarray(d, dtype=float).reshape(-1)[0])
    target = np.asarray(target, dtype=float)
    lam = np.broadcast_to(np.asarray(lam, dtype=float), target.shape)
    n_samples, n = target.size, a.shape[0]
    gains = np.empty((n_samples, n))
    offsets = np.empty(n_samples)
    p = np.zeros((n, n))
    s = np.zeros(n)
    qcc = np.outer(cv, cv)
    for k in range(n_samples - 1, -1, -1):
        pb = p @ bv
        r = dv * dv + lam[k] + bv @ pb
        kk = (pb @ a + dv * cv) / r
        gains[k] = kk
        offsets[k] = (dv * target[k] + bv @ s) / r
        a_cl = a - np.outer(bv, kk)
        s = a_cl.T @ s + (cv - dv * kk) * target[k]
        p = qcc + a.T @ p @ a - np.outer(kk, kk) * r
        p = 0.5 * (p + p.T)
    f = np.empty(n_samples)
    x = np.zeros(n)
    for k in range(n_samples):
        f[k] = offsets[k] - gains[k] @ x
        x = a @ x + bv * f[k]
    return f


def plain_scan(ms, w, z0):
    """States ``z_t`` (before step t) of ``z_(t+1) = M_t z_t + w_t``, and ``z_T``."""
    z = np.asarray(z0, dtype=float).copy()
    out = np.empty_like(w)
    for t in range(w.shape[0]):
        out[t] = z
        z = ms[t] @ z + w[t]
    return out, z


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
    rec = run_trial(HammersteinPlant(params), controller, np.zeros(n), np.zeros(n))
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
    defaults = {'divergence_factor': 2.0, 'max_rollbacks': 3}
    for name, value in {**defaults, **kwargs}.items():
        setattr(learner, name, value)
    return learner


def learning_case(mass=1.0, motor_constant=1.0, i_max=10.0, noise_std=2e-8,
                  mass_error=None, error_limit=2e-3, trials=10, fit=True, guard=True):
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
    cfg = small_config(dict(TWO_MOVES, error_limit=error_limit), plant, learner_params)
    backend = SimulationBackend(cfg)
    learner = shared_learner(cfg.nominal_model, **({} if guard else
                                                   {'divergence_factor': math.inf}))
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
        w = learner.fit(backend.sample_time, backend.gains)
        out.update(phi=w.phi / i_max, theta2=float(w.theta[1]) / truth_theta2,
                   phi_std=w.std.get('phi', math.nan) / w.phi,
                   phi_over_peak=w.phi / out['peak_f'], clipped=w.clipped,
                   linear_theta2=float(learner.linear.theta[1]) / truth_theta2)
    return out
