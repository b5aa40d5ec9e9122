"""
The simulated inverse of a rigid body with Coulomb friction: a feedforward operator.

The rows of :func:`~wirebonder_ff.core.bases.feedforward_basis` are functions of
the reference alone. On a stage with Coulomb friction that is not enough: the
friction force depends on the velocity the stage *has*, and around a move start
the velocity passes through the smoothing velocity v_s (about 1 mm/s) within a
fraction of a sample, where the friction acts like a damping ``F_c / v_s`` far
stiffer than the stage itself. This operator instead simulates the model

    theta_m dv/dt = x_k - theta_v v - theta_c tanh(v / v_s),   dy/dt = v

(``theta_v = d / Kf`` [A s/m], ``theta_m = m / Kf`` [A s^2/m], ``theta_c = F_c /
Kf`` [A], the gains of the ``velocity``, ``acceleration`` and ``coulomb`` bases)
from rest at ``r_0`` and chooses each zero-order-hold input ``x_k`` [A] so that
the model's position at ``t_k+1`` equals ``r_k+1``: a position deadbeat inverse,
sample by sample (:func:`simulated_inverse`). Like the finite-difference rows it
feeds the output nonlinearity h and is previewed by the loop delay by
:func:`~wirebonder_ff.core.feedforward.compute_feedforward`.

A ZOH double integrator has its zero at -1, so the deadbeat input alternates
sample to sample after a move start; that is what NOILC learns on such a
stage too (its f_NOILC has the same Nyquist-rate content), and what no smooth
function of the reference reproduces.

Integration: where the friction is saturated over the whole hold interval
(``|v| >= SATURATED * v_s`` at both ends; the velocity is monotone in between),
near rest (``|v| <= NEAR_REST * v_s``: tanh linear, a damping ``theta_c / v_s``)
or absent, the interval is solved in closed form (a linear first-order ODE);
elsewhere by RK4 over sub-steps of at most :data:`STIFF_STEP` over the local
stiffness, with Newton on ``x_k`` through the forward sensitivity
``d y(t_k+1) / d x_k``. The theta-Jacobian (:func:`inverse_jacobian`) is by
forward differences. A Python loop over the samples: about 10-30 ms for
N = 1321; it runs when a task is loaded (controller) or fitted, never in the
servo loop.

Array convention as everywhere: signals are 1-D arrays over the trial's
samples, rows of a Jacobian one per theta.
"""

import math

import numpy as np

from .bases import feedforward_basis, RIPPLE_BASES, RIPPLE_FLOOR, RIPPLE_PERIOD

__all__ = ['INVERSES', 'INVERSE_BASES', 'SATURATED', 'NEAR_REST', 'STIFF_STEP', 'RIPPLE_CAP',
           'check_inverse_bases', 'admissible_gains', 'output_dynamics', 'prefiltered_reference',
           'ripple_modulation', 'simulated_inverse', 'inverse_jacobian']

#: How a feedforward computes the input x of h: ``bases`` (the rows ``Psi(r) theta``) or
#: ``simulated`` (:func:`simulated_inverse`); ``feedforward.inverse``,
#: ``ModelSpec.inverse``.
INVERSES = ('bases', 'simulated')

#: The bases whose gains the simulated inverse holds (``acceleration`` required); ``jerk``
#: and ``snap`` are the output dynamics (:func:`output_dynamics`), ``ripple_sin`` and
#: ``ripple_cos`` a force ripple (:func:`ripple_modulation`).
INVERSE_BASES = ('velocity', 'acceleration', 'coulomb', 'jerk', 'snap', 'ripple_sin',
                 'ripple_cos')

#: ``|v| / v_s`` beyond which tanh(v / v_s) is taken as its sign (1 - 8e-18 at 20).
SATURATED = 20.0

#: ``|v| / v_s`` below which tanh(v / v_s) is taken as linear: the friction force is off
#: by ``theta_c (v / v_s)^3 / 3``, below 1e-10 theta_c.
NEAR_REST = 1e-3

#: Largest RK4 sub-step times the local stiffness ``(theta_v + theta_c / v_s) / theta_m``.
STIFF_STEP = 0.1

_NEWTON_ITERATIONS = 30


def check_inverse_bases(bases, theta):
    """
    Validate the basis and gains of a simulated inverse; return its physical gains.

    Parameters
    ----------
    bases : sequence of str
        A subset of :data:`INVERSE_BASES` with ``acceleration``.
    theta : array_like
        One gain per basis.

    Returns
    -------
    tuple of float
        ``(theta_v, theta_m, theta_c)``; an absent basis gives 0.

    Raises
    ------
    ValueError
        A basis outside :data:`INVERSE_BASES`, no ``acceleration``, theta not
        one finite value per basis, ``theta_m <= 0``, ``theta_c < 0`` or a
        negative ``jerk`` / ``snap`` gain.

    """
    bases = tuple(bases)
    extra = [b for b in bases if b not in INVERSE_BASES]
    if extra or 'acceleration' not in bases or len(set(bases)) != len(bases):
        raise ValueError(f'feedforward.inverse simulated needs feedforward.bases from '
                         f'{", ".join(INVERSE_BASES)} with acceleration, each once; got '
                         f'{list(bases)}')
    theta = np.asarray(theta, dtype=float)
    if theta.shape != (len(bases),) or not np.all(np.isfinite(theta)):
        raise ValueError(f'feedforward.theta = {theta.tolist()} must be {len(bases)} finite '
                         f'values, one per basis {list(bases)}')
    gains = dict(zip(bases, theta.tolist()))
    out = (gains.get('velocity', 0.0), gains['acceleration'], gains.get('coulomb', 0.0))
    if out[1] <= 0.0:
        raise ValueError(f'feedforward.inverse simulated: the acceleration gain (m / Kf) = '
                         f'{out[1]!r} must be > 0')
    if out[2] < 0.0:
        raise ValueError(f'feedforward.inverse simulated: the coulomb gain (F_c / Kf) = '
                         f'{out[2]!r} must be >= 0')
    for name in ('jerk', 'snap'):
        if gains.get(name, 0.0) < 0.0:
            raise ValueError(f'feedforward.inverse simulated: the {name} gain = '
                             f'{gains[name]!r} must be >= 0 (a lag or a mode)')
    if math.hypot(gains.get('ripple_sin', 0.0), gains.get('ripple_cos', 0.0)) >= 1.0:
        raise ValueError('feedforward.inverse simulated: the ripple amplitude '
                         'hypot(ripple_sin, ripple_cos) must be < 1')
    return out


#: Largest ripple amplitude hypot(c_s, c_c) :func:`admissible_gains` leaves.
RIPPLE_CAP = 0.9


def admissible_gains(bases, theta, least_mass):
    """
    Project gains onto those of a simulated inverse (:func:`check_inverse_bases`).

    ILC-BF relearns every gain of a simulated model from the trials of one
    reference; noise can carry a small jerk or snap gain below zero (realtime,
    the combined plant: snap -1.4e-7 on the seventh reference), which no model
    plant has and the controller refuses. The gains are clipped instead: the
    acceleration gain to at least ``least_mass``, the coulomb, jerk and snap
    gains to at least 0, the ripple amplitude to at most :data:`RIPPLE_CAP`.

    Parameters
    ----------
    bases : sequence of str
        The model's bases.
    theta : array_like
        One gain per basis.
    least_mass : float
        The least acceleration gain theta_m [A s^2/m], > 0.

    Returns
    -------
    numpy.ndarray
        The projected gains (a copy).

    """
    theta = np.array(theta, dtype=float)
    index = {b: i for i, b in enumerate(bases)}
    theta[index['acceleration']] = max(theta[index['acceleration']], float(least_mass))
    for name in ('coulomb', 'jerk', 'snap'):
        if name in index:
            theta[index[name]] = max(theta[index[name]], 0.0)
    if 'ripple_sin' in index or 'ripple_cos' in index:
        rows = [index[b] for b in RIPPLE_BASES if b in index]
        amplitude = math.hypot(*theta[rows])
        if amplitude > RIPPLE_CAP:
            theta[rows] *= RIPPLE_CAP / amplitude
    return theta


def ripple_modulation(rm, bases, theta, ripple_period=RIPPLE_PERIOD):
    """
    Return the relative force constant ``1 + c_s sin + c_c cos`` over each hold interval.

    ``c_s``, ``c_c`` are the gains of ``ripple_sin`` / ``ripple_cos``: the model's motor
    constant is ``Kf (1 + c_s sin(2 pi p / P) + c_c cos(2 pi p / P))``, taken at the
    mass reference's midpoint ``(rm_k + rm_k+1) / 2`` of the interval, as the ripple
    rows do (:func:`~wirebonder_ff.core.bases.feedforward_basis`); at least
    :data:`~wirebonder_ff.core.bases.RIPPLE_FLOOR`.

    Parameters
    ----------
    rm : numpy.ndarray
        Mass reference [m], shape ``(N,)``.
    bases, theta
        As :func:`check_inverse_bases`.
    ripple_period : float
        P [m], > 0.

    Returns
    -------
    numpy.ndarray or None
        Shape ``(N,)`` [-]; None without ripple gains.

    """
    gains = dict(zip(tuple(bases), np.asarray(theta, dtype=float).tolist()))
    names = tuple(b for b in RIPPLE_BASES if b in gains)
    if not names:
        return None
    # The ripple rows themselves (they do not use the sample time).
    rows = feedforward_basis(rm, 1.0, names, ripple_period=ripple_period)
    return np.maximum(1.0 + np.array([gains[b] for b in names]) @ rows, RIPPLE_FLOOR)


def output_dynamics(bases, theta):
    """
    Return the output dynamics ``(c1, c2)`` [s, s^2] of a simulated inverse.

    The jerk and snap gains of a simulated inverse are those of the rows,
    ``theta_j = theta_m c1`` and ``theta_s = theta_m c2``: the model's encoder
    follows its mass through ``1 / (1 + c1 s + c2 s^2)`` (a flexible mode
    ``c1 = 2 zeta / w``, ``c2 = 1 / w^2``; a current-loop lag ``c1 = 1 / w_c``,
    ``c2 = 0``, to first order), and the inverse brings the mass along the
    pre-filtered reference ``r + c1 r' + c2 r''`` (:func:`simulated_inverse`).

    Parameters
    ----------
    bases, theta
        As :func:`check_inverse_bases`.

    Returns
    -------
    tuple of float
        ``(c1, c2)``; 0 for an absent basis.

    """
    _, theta_m, _ = check_inverse_bases(bases, theta)
    gains = dict(zip(tuple(bases), np.asarray(theta, dtype=float).tolist()))
    return gains.get('jerk', 0.0) / theta_m, gains.get('snap', 0.0) / theta_m


def prefiltered_reference(r, sample_time, c1, c2):
    """
    Return the mass reference ``r + c1 r' + c2 r''`` [m] of output dynamics (c1, c2).

    Derivatives by central differences over the samples, the reference held
    beyond its ends (a task starts and ends at rest). Without output dynamics
    (``c1 = c2 = 0``) r itself.

    Parameters
    ----------
    r : numpy.ndarray
        Reference [m], shape ``(N,)``.
    sample_time : float
        Ts [s].
    c1, c2 : float
        See :func:`output_dynamics` [s, s^2].

    Returns
    -------
    numpy.ndarray
        Shape ``(N,)`` [m].

    """
    r = np.asarray(r, dtype=float)
    if c1 == 0.0 and c2 == 0.0:
        return r
    ext = np.concatenate(([r[0]], r, [r[-1]]))
    ts = float(sample_time)
    velocity = (ext[2:] - ext[:-2]) / (2.0 * ts)
    acceleration = (ext[2:] - 2.0 * ext[1:-1] + ext[:-2]) / (ts * ts)
    return r + c1 * velocity + c2 * acceleration


def _linear_interval(ts, theta_v, theta_m):
    """
    Return ``(decay, e1, e2)`` of ``theta_m v' = u - theta_v v`` over one hold ``ts``.

    ``v(ts) = decay v0 + e1 u / theta_m`` and ``y(ts) - y0 = e1 v0 + e2 u / theta_m``.
    """
    c = theta_v / theta_m
    z = -c * ts
    if abs(z) < 1e-3:
        e1 = ts * (1.0 + z / 2.0 + z * z / 6.0 + z ** 3 / 24.0)
        e2 = ts * ts * (0.5 + z / 6.0 + z * z / 24.0 + z ** 3 / 120.0)
    else:
        e1 = ts * math.expm1(z) / z
        e2 = ts * ts * (math.expm1(z) - z) / (z * z)
    return math.exp(z), e1, e2


def simulated_inverse(r, sample_time, theta, bases=INVERSE_BASES, coulomb_velocity=1e-3,
                      ripple_period=RIPPLE_PERIOD):
    """
    Position deadbeat input of the rigid body with Coulomb friction for a reference.

    Parameters
    ----------
    r : numpy.ndarray
        Reference [m], shape ``(N,)``, N >= 2; the model starts at rest at ``r_0``.
    sample_time : float
        Ts [s], > 0.
    theta : array_like
        One gain per basis: ``velocity`` [A s/m], ``acceleration`` [A s^2/m],
        ``coulomb`` [A], ``jerk`` [A s^3/m], ``snap`` [A s^4/m] (see
        :func:`check_inverse_bases`).
    bases : sequence of str
        Subset of :data:`INVERSE_BASES`, with ``acceleration``.
    coulomb_velocity : float
        Smoothing velocity v_s [m/s], > 0 (used with ``coulomb``).
    ripple_period : float
        Period P [m] of the ripple gains, > 0 (used with ``ripple_sin`` /
        ``ripple_cos``).

    Returns
    -------
    numpy.ndarray
        x [A], shape ``(N,)``: ``x_k`` held over ``[t_k, t_k+1]`` brings the model
        to ``rm_k+1``; the last sample holds the model at ``rm_N-1``. ``rm`` is
        r itself, or with ``jerk`` / ``snap`` the mass reference of the output
        dynamics (:func:`prefiltered_reference`, :func:`output_dynamics`). With
        ripple gains the current is divided by the interval's relative force
        constant (:func:`ripple_modulation`).

    """
    theta_v, theta_m, theta_c = check_inverse_bases(bases, theta)
    r = np.asarray(r, dtype=float)
    if r.ndim != 1 or r.size < 2 or not np.all(np.isfinite(r)):
        raise ValueError('the reference must be finite, 1-D, with at least 2 samples')
    ts = float(sample_time)
    if not (math.isfinite(ts) and ts > 0.0):
        raise ValueError(f'sample_time = {sample_time!r} must be finite and > 0')
    r = prefiltered_reference(r, ts, *output_dynamics(bases, theta))
    vs = float(coulomb_velocity)
    if theta_c > 0.0 and not (math.isfinite(vs) and vs > 0.0):
        raise ValueError(f'coulomb_velocity = {coulomb_velocity!r} must be finite and > 0')
    decay, e1, e2 = _linear_interval(ts, theta_v, theta_m)
    stiffness = (theta_v + (theta_c / vs if theta_c > 0.0 else 0.0)) / theta_m
    substeps = max(1, math.ceil(ts * stiffness / STIFF_STEP))
    h = ts / substeps
    limit = SATURATED * vs
    small = NEAR_REST * vs
    f_decay, f1, f2 = _linear_interval(ts, theta_v + theta_c / vs, theta_m) if theta_c > 0.0 \
        else (decay, e1, e2)
    n = r.size
    out = np.empty(n)
    targets = r.tolist()[1:] + [float(r[-1])]
    y, v = float(r[0]), 0.0
    for k in range(n):
        step = targets[k] - y
        if theta_c == 0.0 or abs(v) >= limit:
            sign = 0.0 if theta_c == 0.0 else math.copysign(1.0, v)
            x = theta_c * sign + theta_m * (step - e1 * v) / e2
            v_end = decay * v + e1 * (x - theta_c * sign) / theta_m
            if theta_c == 0.0 or (v_end * sign >= limit):
                out[k] = x
                y, v = targets[k], v_end
                continue
        elif abs(v) <= small:
            # Near rest: tanh(v / v_s) = v / v_s (NEAR_REST), a damping theta_c / v_s.
            x = theta_m * (step - f1 * v) / f2
            v_end = f_decay * v + f1 * x / theta_m
            if abs(v_end) <= small:
                out[k] = x
                y, v = targets[k], v_end
                continue
        x = theta_c * math.tanh(v / vs) + theta_m * (step - e1 * v) / e2
        for _ in range(_NEWTON_ITERATIONS):
            dy, v_end, dy_dx, dv_dx = _rk4_interval(v, x, h, substeps, theta_v, theta_m,
                                                    theta_c, vs)
            dx = (step - dy) / dy_dx
            x += dx
            if abs(dx) <= 1e-10 * (abs(x) + 1e-6):
                break  # the last step to first order: its square is below 1e-20
        out[k] = x
        y, v = y + dy + dy_dx * dx, v_end + dv_dx * dx
    modulation = ripple_modulation(r, bases, theta, ripple_period)
    return out if modulation is None else out / modulation


def _rk4_interval(v, x, h, substeps, theta_v, theta_m, theta_c, vs):
    """RK4 over one hold interval: ``(y_end - y0, v_end, d y_end / d x, d v_end / d x)``."""
    inv_m = 1.0 / theta_m
    tanh = math.tanh
    dy = 0.0
    s_y = 0.0  # d dy / d x
    s_v = 0.0  # d v / d x
    for _ in range(substeps):
        # acceleration a(v) and its derivative da/dv; da/dx = inv_m
        t1 = tanh(v / vs)
        a1 = (x - theta_v * v - theta_c * t1) * inv_m
        g1 = -(theta_v + theta_c * (1.0 - t1 * t1) / vs) * inv_m
        v2 = v + 0.5 * h * a1
        t2 = tanh(v2 / vs)
        a2 = (x - theta_v * v2 - theta_c * t2) * inv_m
        g2 = -(theta_v + theta_c * (1.0 - t2 * t2) / vs) * inv_m
        v3 = v + 0.5 * h * a2
        t3 = tanh(v3 / vs)
        a3 = (x - theta_v * v3 - theta_c * t3) * inv_m
        g3 = -(theta_v + theta_c * (1.0 - t3 * t3) / vs) * inv_m
        v4 = v + h * a3
        t4 = tanh(v4 / vs)
        a4 = (x - theta_v * v4 - theta_c * t4) * inv_m
        g4 = -(theta_v + theta_c * (1.0 - t4 * t4) / vs) * inv_m
        # sensitivities of the stages to x
        d1 = inv_m + g1 * s_v
        d2 = inv_m + g2 * (s_v + 0.5 * h * d1)
        d3 = inv_m + g3 * (s_v + 0.5 * h * d2)
        d4 = inv_m + g4 * (s_v + h * d3)
        dy += h * v + h * h / 6.0 * (a1 + a2 + a3)
        s_y += h * s_v + h * h / 6.0 * (d1 + d2 + d3)
        v += h / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        s_v += h / 6.0 * (d1 + 2.0 * d2 + 2.0 * d3 + d4)
    return dy, v, s_y, s_v


def inverse_jacobian(r, sample_time, theta, bases=INVERSE_BASES, coulomb_velocity=1e-3,
                     ripple_period=RIPPLE_PERIOD, relative_step=1e-6):
    """
    Return the simulated inverse and its derivatives with respect to theta.

    Parameters
    ----------
    r, sample_time, theta, bases, coulomb_velocity, ripple_period
        As :func:`simulated_inverse`.
    relative_step : float
        Forward-difference step relative to ``|theta_i|`` (for a zero gain
        ``relative_step`` times the acceleration gain, times Ts for ``jerk``
        and Ts^2 for ``snap``).

    Returns
    -------
    x : numpy.ndarray
        Shape ``(N,)`` [A].
    jacobian : numpy.ndarray
        ``dx / dtheta``, shape ``(len(bases), N)``.

    """
    theta = np.asarray(theta, dtype=float)
    x = simulated_inverse(r, sample_time, theta, bases, coulomb_velocity, ripple_period)
    jac = np.empty((theta.size, x.size))
    theta_m = abs(theta[list(bases).index('acceleration')]) if 'acceleration' in bases else 1.0
    ts = float(sample_time)
    for i, name in enumerate(bases):
        # A zero gain steps by its scale: theta_m times Ts per derivative beyond the second.
        floor = 1e-2 if name in RIPPLE_BASES else \
            theta_m * {'jerk': ts, 'snap': ts * ts}.get(name, 1.0)
        step = relative_step * max(abs(theta[i]), floor)
        moved = theta.copy()
        moved[i] += step
        jac[i] = (simulated_inverse(r, sample_time, moved, bases, coulomb_velocity,
                                    ripple_period) - x) / step
    return x, jac
