"""
Coulomb friction in NOILC: its estimate from a trial, and a time-varying learning model.

A smoothed Coulomb friction ``F_c tanh(v / v_s)`` acts, linearised along a
trajectory, as the extra damping ``c(v) = (F_c / v_s) sech^2(v / v_s)``: about
``F_c / v_s`` at rest (thousands of N s/m for a few % of the peak force at
``v_s = 1 mm/s``, against a few N s/m of viscous damping) and zero while the
stage moves. An LTI model of ``SP`` is then 10-40 x too sensitive in the dwells
and NOILC corrects the error there by about a quarter per trial.

:func:`estimate_friction` fits ``F_c / Kf`` [A] and ``v_s`` [m/s] to one trial
record (the force balance ``i = (m/Kf) a + (d/Kf) v + (F_c/Kf) tanh(v / v_s) + b``
over the samples where the command is small enough for the saturation to be
linear, ``a`` and ``v`` from the low-passed encoder reading, ``v_s`` on a grid).
:class:`FrictionNoilc` is the NOILC update through the nominal model with the
damping ``d + c(v_k)`` at every sample, ``v_k`` the encoder velocity of the
trial learned from (its closed-loop ``SP`` is time-varying; the finite-horizon
LQ problem is solved by the time-varying Riccati and costate sweeps, O(N)).
"""

from dataclasses import dataclass, replace

import numpy as np
from scipy.signal import butter, filtfilt

from .noilc import NoilcSolution
from .sensitivity import ProcessSensitivity

__all__ = ['FrictionEstimate', 'estimate_friction', 'friction_damping', 'FrictionNoilc',
           'ltv_tracking',
           'SIGNIFICANT_FRACTION', 'ESTIMATE_CUTOFF', 'MODE_MARGIN', 'estimate_cutoff']

#: The friction model is used when F_c / Kf exceeds this fraction of the peak |command|.
SIGNIFICANT_FRACTION = 0.002
#: Commands below this fraction of the peak |command| enter the fit (saturation ~linear).
_SMALL_COMMAND = 0.3
#: Low-pass of the estimate, a fraction of Nyquist (600 Hz at 2 kHz): the friction
#: force steps within a sample or two at every velocity reversal of a move, and a
#: lower cut-off smears the step (at 150 Hz F_c/Kf came out 25 % low on friction 5 %,
#: and NOILC through it 1.93 x the floor against 1.36 x at 600 Hz, scripts/plant_study.py).
#: The learner lowers it to half the lowest identified flexible mode
#: (:data:`MODE_MARGIN`): the force balance has no mode, and a 300 Hz one passed at
#: 600 Hz reads as friction (flex_300: "found" and NOILC through it 10 x the floor).
ESTIMATE_CUTOFF = 0.6
#: The cut-off is at most this fraction of the lowest identified flexible mode.
MODE_MARGIN = 0.5
_LEVELS = 32  # sech^2 levels of the damping (closed loops precomputed per level)


@dataclass(frozen=True)
class FrictionEstimate:
    """
    Coulomb friction estimated from one trial.

    Attributes
    ----------
    coulomb_over_kf : float
        F_c / Kf [A].
    smoothing_velocity : float
        v_s [m/s].
    peak_command : float
        Peak |u| of the trial [A] (the scale of the significance test).
    samples : int
        Number of samples in the fit.

    """

    coulomb_over_kf: float
    smoothing_velocity: float
    peak_command: float
    samples: int

    @property
    def significant(self):
        """Tell whether F_c / Kf exceeds ``SIGNIFICANT_FRACTION`` of the peak command."""
        return self.coulomb_over_kf > SIGNIFICANT_FRACTION * self.peak_command

    def as_dict(self):
        """Return the estimate as plain floats (results, replies)."""
        return {'coulomb_over_kf': float(self.coulomb_over_kf),
                'smoothing_velocity': float(self.smoothing_velocity),
                'significant': bool(self.significant), 'samples': int(self.samples)}


def estimate_friction(y, u_applied, sample_time, delay_samples, cutoff=ESTIMATE_CUTOFF):
    """
    Fit F_c / Kf and v_s to one trial.

    Parameters
    ----------
    y, u_applied : numpy.ndarray
        Encoder reading [m] and the applied command [A] of a trial, shape ``(N,)``.
    sample_time : float
        Ts [s].
    delay_samples : int
        Loop delay d plus the model's input delay [samples]: ``u_applied[k]``
        acts over ``[t_k+d, t_k+d+1]``.
    cutoff : float
        Cut-off of the zero-phase low-pass on y and the current, as a fraction
        of the Nyquist frequency [-], in (0, 1).

    Returns
    -------
    FrictionEstimate
        The estimate; ``coulomb_over_kf`` is 0 when the fit finds none.

    """
    y = np.asarray(y, dtype=float)
    u = np.asarray(u_applied, dtype=float)
    d = int(delay_samples)
    if not 0.0 < cutoff < 1.0:
        raise ValueError(f'cutoff = {cutoff!r} must be in (0, 1) (a fraction of Nyquist)')
    b, a = butter(2, cutoff)
    current = np.concatenate([np.zeros(d), u[:u.size - d]])  # over [t_k, t_k+1]
    current = filtfilt(b, a, 0.5 * (current + np.concatenate([[0.0], current[:-1]])))
    v = np.gradient(filtfilt(b, a, y)) / sample_time
    acc = np.gradient(v) / sample_time
    peak = float(np.max(np.abs(u))) if u.size else 0.0
    use = np.abs(current) < _SMALL_COMMAND * peak
    use[:20] = use[-20:] = False
    best = (np.inf, 1e-3, 0.0)
    if np.count_nonzero(use) < 50:
        return FrictionEstimate(0.0, 1e-3, peak, int(np.count_nonzero(use)))
    for vs in np.geomspace(1e-4, 2e-2, 61):
        x = np.column_stack([acc, v, np.tanh(v / vs), np.ones_like(v)])[use]
        theta = np.linalg.lstsq(x, current[use], rcond=None)[0]
        cost = float(np.sum((x @ theta - current[use]) ** 2))
        if cost < best[0]:
            best = (cost, float(vs), float(theta[2]))
    return FrictionEstimate(max(best[2], 0.0), best[1], peak, int(np.count_nonzero(use)))


def estimate_cutoff(sample_time, flex_frequency_hz=()):
    """
    Return the low-pass cut-off of :func:`estimate_friction` for a model [-, of Nyquist].

    Parameters
    ----------
    sample_time : float
        Ts [s].
    flex_frequency_hz : sequence of float
        The model's flexible modes [Hz] (identified).

    Returns
    -------
    float
        ``ESTIMATE_CUTOFF``, or ``MODE_MARGIN`` x the lowest mode if that is lower.

    """
    nyquist = 0.5 / sample_time
    modes = [f for f in flex_frequency_hz if f > 0.0]
    if not modes:
        return ESTIMATE_CUTOFF
    return min(ESTIMATE_CUTOFF, MODE_MARGIN * min(modes) / nyquist)


def friction_damping(y, estimate, sample_time):
    """
    Return the linearised friction ``sech^2(v_k / v_s)`` along a trial, in [0, 1].

    Parameters
    ----------
    y : numpy.ndarray
        Encoder reading of the trial [m].
    estimate : FrictionEstimate
        The friction.
    sample_time : float
        Ts [s].

    Returns
    -------
    numpy.ndarray
        ``sech^2(v_k / v_s)`` with v the central difference of y [-]; the damping
        at sample k is ``Kf_hat (F_c / Kf) / v_s`` times this.

    """
    v = np.gradient(np.asarray(y, dtype=float)) / sample_time
    return 1.0 / np.cosh(np.clip(v / estimate.smoothing_velocity, -30.0, 30.0)) ** 2


class FrictionNoilc:
    """
    NOILC through the nominal model with the friction damping along the last trial.

    Parameters
    ----------
    nominal : wirebonder_ff.core.nominal.NominalModel
        The nominal model (servo rate set).
    gains : wirebonder_ff.core.feedback.PidGains
        Feedback gains.
    delay_samples : int
        Loop delay d.
    estimate : FrictionEstimate
        The friction (significant).
    solver : wirebonder_ff.core.noilc.NoilcSolver
        The LTI solver whose weights (wf_relative, end window) are used.

    """

    def __init__(self, nominal, gains, delay_samples, estimate, solver):
        self.estimate = estimate
        self.solver = solver
        c_rest = nominal.motor_constant * estimate.coulomb_over_kf / estimate.smoothing_velocity
        self._a = []
        for q in np.linspace(0.0, 1.0, _LEVELS + 1):
            m = replace(nominal, damping=nominal.damping + q * c_rest)
            sp = ProcessSensitivity.from_nominal(m, gains, delay_samples)
            self._a.append(np.asarray(sp.a, dtype=float))
        sp0 = solver.sp
        self._b = np.asarray(sp0.b, dtype=float).reshape(-1)
        self._c = np.asarray(sp0.c, dtype=float).reshape(-1) / solver._sigma
        self._d = float(np.asarray(sp0.d, dtype=float).reshape(-1)[0]) / solver._sigma
        self._sigma = solver._sigma

    def _weights(self, n):
        s = self.solver
        w = np.ones(n)
        e = min(s.end_samples, n)
        if e:
            ramp = s.ramp_samples
            w[n - e:] = s.end_weight
            if ramp:
                w[n - e:n - e + ramp] = s.end_weight ** (np.arange(1, ramp + 1) / ramp)
        return s.wf_relative * w

    def apply(self, levels, f):
        """Return ``SP_k f`` (zero initial state) [m] for the level index per sample."""
        x = np.zeros(self._b.size)
        out = np.empty(len(f))
        for k, fk in enumerate(f):
            out[k] = self._c @ x + self._d * fk
            x = self._a[levels[k]] @ x + self._b * fk
        return out * self._sigma

    def update(self, error, feedforward, y, sample_time):
        """
        One NOILC update through the time-varying model.

        Parameters
        ----------
        error, feedforward, y : numpy.ndarray
            e_j [m], f_j [A] and the encoder reading [m] of the trial.
        sample_time : float
            Ts [s].

        Returns
        -------
        wirebonder_ff.core.noilc.NoilcSolution
            f_{j+1} and the model's prediction of e_{j+1}.

        """
        f_j = np.asarray(feedforward, dtype=float)
        q = friction_damping(y, self.estimate, sample_time)
        levels = np.rint(q * _LEVELS).astype(int)
        target = (np.asarray(error, dtype=float) + self.apply(levels, f_j)) / self._sigma
        f = ltv_tracking(self._a, levels, self._b, self._c, self._d, target,
                         self._weights(f_j.size))
        predicted = error - self.apply(levels, f - f_j)
        return NoilcSolution(f=f, predicted_error=predicted, transient=f.size)


def ltv_tracking(a_levels, levels, b, c, d, target, lam):
    """
    Solve time-varying finite-horizon LQ tracking by Riccati and costate sweeps, O(N).

    Minimises ``sum_k (target_k - C x_k - D f_k)^2 + lam_k f_k^2`` subject to
    ``x_(k+1) = A_(levels[k]) x_k + B f_k``, ``x_0 = 0``.

    Parameters
    ----------
    a_levels : numpy.ndarray
        State matrices, shape ``(n_levels, n, n)``.
    levels : numpy.ndarray
        Index into ``a_levels`` per sample, shape ``(N,)``, integer.
    b, c : numpy.ndarray
        Input and output vectors, shape ``(n,)``.
    d : float
        Feedthrough.
    target : numpy.ndarray
        Target output, shape ``(N,)``.
    lam : numpy.ndarray
        Input weight per sample, shape ``(N,)``.

    Returns
    -------
    numpy.ndarray
        The minimising input f, shape ``(N,)``.

    """
    n_samples, n = target.size, b.size
    gains = np.empty((n_samples, n))
    offsets = np.empty(n_samples)
    p = np.zeros((n, n))
    s = np.zeros(n)
    qcc = np.outer(c, c)
    for k in range(n_samples - 1, -1, -1):
        a = a_levels[levels[k]]
        pb = p @ b
        r = d * d + lam[k] + b @ pb
        kk = (pb @ a + d * c) / r
        gains[k] = kk
        offsets[k] = (d * target[k] + b @ s) / r
        s = (a - np.outer(b, kk)).T @ s + (c - d * kk) * target[k]
        p = qcc + a.T @ p @ a - np.outer(kk, kk) * r
        p = 0.5 * (p + p.T)
    f = np.empty(n_samples)
    x = np.zeros(n)
    for k in range(n_samples):
        f[k] = offsets[k] - gains[k] @ x
        x = a_levels[levels[k]] @ x + b * f[k]
    return f
