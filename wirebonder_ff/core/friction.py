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

from .feedback import pid_transfer_function
from .noilc import NoilcSolution
from .sensitivity import closed_loop_process_sensitivity, delayed_input

__all__ = ['FrictionEstimate', 'estimate_friction', 'friction_damping', 'FrictionNoilc',
           'ltv_tracking', 'closed_loop_input_parts', 'REST_STEP_WEIGHT',
           'SIGNIFICANT_FRACTION', 'ESTIMATE_CUTOFF', 'MODE_MARGIN', 'estimate_cutoff',
           'force_balance_signals', 'check_cutoff']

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
#: Weight of the step ``(f - f_j)^2`` at a sample where the trial was at rest (times
#: its ``sech^2`` level), relative to ``max|SP_hat|^2`` like ``ilc.wf_relative``: a
#: trust region. At rest the linearised friction is a damping of ``F_c / v_s``, and the
#: model says a current there barely moves the stage, so NOILC put up to 16 A into
#: the rest before the first move (friction 5 %); the stage breaks away at ``F_c / Kf``
#: and the next trial's start was 30 x worse. 3e-5: friction 5 % 1.26-1.51 x the floor
#: in 10 trials over five noise seeds (1.5-26 x without it); 1e-4 1.5-1.7 x, 3e-4 and
#: more stall at rest (5-200 x), 1e-5 1.3-1.4 x (scripts/plant_study.py --seeds).
REST_STEP_WEIGHT = 3e-5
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


def check_cutoff(cutoff):
    """Raise ``ValueError`` unless a low-pass cut-off is in (0, 1) (a fraction of Nyquist)."""
    if not 0.0 < cutoff < 1.0:
        raise ValueError(f'cutoff = {cutoff!r} must be in (0, 1) (a fraction of Nyquist)')


def force_balance_signals(y, u_applied, sample_time, delay_samples, cutoff, lost_at=()):
    """
    Return the signals of a force balance over one trial, zero-phase low-passed.

    Shared by :func:`estimate_friction` and
    :func:`~.saturation_slope.estimate_slope`.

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
        Cut-off of the zero-phase low-pass, a fraction of Nyquist [-], in (0, 1).
    lost_at : sequence of int
        Samples whose encoder reading never arrived (``meta['lost_at']``: the record
        holds the previous reading there); bridged by linear interpolation, since a
        held reading differentiated twice is an acceleration spike of ``v / Ts``.

    Returns
    -------
    tuple
        ``(current, lowpass, v, acc)``: the command acting over ``[t_k, t_k+1]``
        [A] (delayed, not filtered); ``lowpass(x)``, the hold-interval value of a
        signal of that timing, centred and low-passed like v and acc; the velocity
        [m/s] and acceleration [m/s^2] of the low-passed reading.

    """
    y = np.array(y, dtype=float)
    u = np.asarray(u_applied, dtype=float)
    d = int(delay_samples)
    check_cutoff(cutoff)
    lost = np.asarray(sorted({int(k) for k in lost_at if 0 <= int(k) < y.size}), dtype=int)
    if lost.size:
        good = np.ones(y.size, dtype=bool)
        good[lost] = False
        if np.count_nonzero(good) >= 2:
            y[lost] = np.interp(lost, np.flatnonzero(good), y[good])
    b, a = butter(2, cutoff)

    def lowpass(x):
        return filtfilt(b, a, 0.5 * (x + np.concatenate([[0.0], x[:-1]])))

    current = np.concatenate([np.zeros(d), u[:u.size - d]])  # over [t_k, t_k+1]
    v = np.gradient(filtfilt(b, a, y)) / sample_time
    return current, lowpass, v, np.gradient(v) / sample_time


def estimate_friction(y, u_applied, sample_time, delay_samples, cutoff=ESTIMATE_CUTOFF,
                      lost_at=()):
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
    lost_at : sequence of int
        Lost readings, bridged (:func:`force_balance_signals`).

    Returns
    -------
    FrictionEstimate
        The estimate; ``coulomb_over_kf`` is 0 when the fit finds none.

    """
    u = np.asarray(u_applied, dtype=float)
    current, lowpass, v, acc = force_balance_signals(y, u, sample_time, delay_samples, cutoff,
                                                     lost_at)
    current = lowpass(current)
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

    Optionally also through the saturation's slope along the trial
    (:mod:`.saturation_slope`): the closed loop is affine in the slope ``s_k`` of
    the plant input, ``A_k = A0 + s_k A1``, ``B_k = s_k B``, so one pair of
    matrices per damping level serves every slope.

    Parameters
    ----------
    nominal : wirebonder_ff.core.nominal.NominalModel
        The nominal model (servo rate set).
    gains : wirebonder_ff.core.feedback.PidGains
        Feedback gains.
    delay_samples : int
        Loop delay d.
    estimate : FrictionEstimate or None
        The friction (significant); None: no friction (the slope alone).
    solver : wirebonder_ff.core.noilc.NoilcSolver
        The LTI solver whose weights (wf_relative, end window) are used.

    """

    def __init__(self, nominal, gains, delay_samples, estimate, solver):
        self.estimate = estimate
        self.solver = solver
        c_rest = 0.0 if estimate is None else \
            nominal.motor_constant * estimate.coulomb_over_kf / estimate.smoothing_velocity
        self._n_levels = _LEVELS if estimate is not None else 0
        self._rest_weight = REST_STEP_WEIGHT if c_rest > 0.0 else 0.0
        self._a, self._a1 = [], []
        for q in np.linspace(0.0, 1.0, self._n_levels + 1):
            m = replace(nominal, damping=nominal.damping + q * c_rest)
            a, a0 = closed_loop_input_parts(m, gains, delay_samples)
            self._a.append(a)
            self._a1.append(a - a0)
        self._a, self._a1 = np.array(self._a), np.array(self._a1)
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

    def _sequence(self, levels, input_gain):
        """Return the state matrices per sample and the input gains (None: 1)."""
        if input_gain is None:
            return self._a, levels, None
        s = np.asarray(input_gain, dtype=float)
        return (self._a[levels] + (s - 1.0)[:, None, None] * self._a1[levels],
                np.arange(s.size), s)

    def apply(self, levels, f, input_gain=None):
        """Return ``SP_k f`` (zero initial state) [m] for the level index per sample."""
        return self._apply(self._sequence(levels, input_gain), f)

    def _apply(self, sequence, f):
        a_seq, index, s = sequence
        b = self._b
        x = np.zeros(b.size)
        out = np.empty(len(f))
        for k, fk in enumerate(f):
            out[k] = self._c @ x + self._d * fk
            x = a_seq[index[k]] @ x + (b if s is None else s[k] * b) * fk
        return out * self._sigma

    def along(self, y, sample_time, input_gain=None):
        """
        Return the model along one trial as an operator: ``.apply(f)`` is ``SP_k f`` [m].

        What :func:`~.correction.corrected_error` needs of SP_hat, time-varying.
        """
        return _Along(self, self._sequence(self.levels(y, sample_time), input_gain))

    def levels(self, y, sample_time):
        """Return the damping level index per sample of a trial (0 without friction)."""
        if self.estimate is None:
            return np.zeros(len(y), dtype=int)
        q = friction_damping(y, self.estimate, sample_time)
        return np.rint(q * _LEVELS).astype(int)

    def update(self, error, feedforward, y, sample_time, input_gain=None):
        """
        One NOILC update through the time-varying model.

        Parameters
        ----------
        error, feedforward, y : numpy.ndarray
            e_j [m], f_j [A] and the encoder reading [m] of the trial.
        sample_time : float
            Ts [s].
        input_gain : numpy.ndarray, optional
            The saturation's slope at every sample [-] (None: 1).

        Returns
        -------
        wirebonder_ff.core.noilc.NoilcSolution
            f_{j+1} and the model's prediction of e_{j+1}.

        """
        f_j = np.asarray(feedforward, dtype=float)
        levels = self.levels(y, sample_time)
        sequence = self._sequence(levels, input_gain)  # built once: N x n x n with a slope
        a_seq, index, s = sequence
        target = (np.asarray(error, dtype=float) + self._apply(sequence, f_j)) / self._sigma
        lam = self._weights(f_j.size)
        if not self._rest_weight:
            f = ltv_tracking(a_seq, index, self._b, self._c, self._d, target, lam,
                             input_gain=s)
        else:
            # The step penalty at rest: min ||t - J f||^2 + lam f^2 + mu (f - f_j)^2 is
            # min ||(t - J c) - J g||^2 + (lam + mu) g^2 with f = c + g,
            # c = mu f_j / (lam + mu).
            mu = self._rest_weight * levels / _LEVELS
            centre = mu * f_j / (lam + mu)
            target = target - self._apply(sequence, centre) / self._sigma
            f = centre + ltv_tracking(a_seq, index, self._b, self._c, self._d, target,
                                      lam + mu, input_gain=s)
        predicted = error - self._apply(sequence, f - f_j)
        return NoilcSolution(f=f, predicted_error=predicted, transient=f.size)


class _Along:
    """The time-varying model of :class:`FrictionNoilc` along one trial."""

    def __init__(self, model, sequence):
        self._model, self._sequence = model, sequence

    def apply(self, f):
        """Return ``SP_k f`` (zero initial state) [m]."""
        return self._model._apply(self._sequence, np.asarray(f, dtype=float))


def closed_loop_input_parts(nominal, gains, delay_samples):
    """
    Return the closed loop's state matrix with the plant input on and off.

    Parameters
    ----------
    nominal : wirebonder_ff.core.nominal.NominalModel
        The model (servo rate set).
    gains : wirebonder_ff.core.feedback.PidGains
        Feedback gains.
    delay_samples : int
        Loop delay d.

    Returns
    -------
    tuple of numpy.ndarray
        ``(A, A0)``: A of :meth:`ProcessSensitivity.from_nominal` and the same loop
        with the plant's input matrix zero; a gain s on the plant input makes it
        ``A0 + s (A - A0)``.

    """
    ts = nominal.sample_time
    ap, bp, cp, dp = delayed_input(nominal.discrete(), delay_samples)
    controller = pid_transfer_function(gains, ts)
    a = closed_loop_process_sensitivity((ap, bp, cp, dp), controller)[0]
    a0 = closed_loop_process_sensitivity((ap, np.zeros_like(bp), cp, dp), controller)[0]
    return a, a0


def ltv_tracking(a_levels, levels, b, c, d, target, lam, input_gain=None):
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
    input_gain : numpy.ndarray, optional
        ``s_k``: the input vector at sample k is ``s_k B`` (None: B).

    Returns
    -------
    numpy.ndarray
        The minimising input f, shape ``(N,)``.

    """
    n_samples, n = target.size, b.size
    b0 = b
    gains = np.empty((n_samples, n))
    offsets = np.empty(n_samples)
    p = np.zeros((n, n))
    s = np.zeros(n)
    qcc = np.outer(c, c)
    for k in range(n_samples - 1, -1, -1):
        a = a_levels[levels[k]]
        b = b0 if input_gain is None else input_gain[k] * b0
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
        x = a_levels[levels[k]] @ x + (b0 if input_gain is None else input_gain[k] * b0) * f[k]
    return f
