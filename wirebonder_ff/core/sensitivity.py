"""
Sensitivity models from the learner's nominal plant and the feedback C.

The process sensitivity ``SP = P / (1 + P C)`` maps the feedforward f [A] to its
contribution to the output (and, with a minus sign, to the error): in a linear
loop ``e = S r - SP f - S v`` (paper eq. 2). The model ``SP_hat`` is built from
the *nominal* linear model, which may differ from the simulated truth. Its
finite-time convolution matrix (paper eq. 1) is lower triangular Toeplitz; it
and its transpose are applied to a signal in O(N) with second-order sections
(``scipy.signal.sosfilt``), never as N x N matrices.
"""

import numpy as np
from scipy.linalg import eigvals
from scipy.signal import sosfilt, sosfreqz, tf2ss, zpk2sos

from .feedback import pid_transfer_function
from .plant import discrete_model

__all__ = ['delayed_input', 'closed_loop_process_sensitivity', 'StateSpaceFilter',
           'ProcessSensitivity']


def delayed_input(plant_ss, delay_samples):
    """
    Put a delay of d samples in front of a discrete plant, as d shift states.

    Parameters
    ----------
    plant_ss : tuple of numpy.ndarray
        ``(Ap, Bp, Cp, Dp)``.
    delay_samples : int
        d >= 0 (the loop delay ``servo.delay_samples``).

    Returns
    -------
    tuple of numpy.ndarray
        ``P z^-d`` with state ``[plant state, u_k-d, ..., u_k-1]``; the plant
        itself for d = 0.

    """
    d = int(delay_samples)
    if d != delay_samples or d < 0:
        raise ValueError(f'delay_samples = {delay_samples!r} must be an integer >= 0')
    ap, bp, cp, dp = (np.atleast_2d(np.asarray(m, dtype=float)) for m in plant_ss)
    if d == 0:
        return ap, bp, cp, dp
    n = ap.shape[0]
    a = np.zeros((n + d, n + d))
    a[:n, :n] = ap
    a[:n, n:n + 1] = bp  # the oldest command drives the plant
    a[n:n + d - 1, n + 1:] = np.eye(d - 1)  # shift towards the oldest
    b = np.zeros((n + d, 1))
    b[-1, 0] = 1.0
    c = np.hstack([cp, np.zeros((cp.shape[0], d))])
    return a, b, c, np.zeros_like(dp)


def closed_loop_process_sensitivity(plant_ss, controller_tf):
    """
    State-space model of ``SP = P / (1 + P C)`` from f to y.

    Parameters
    ----------
    plant_ss : tuple of numpy.ndarray
        ``(Ap, Bp, Cp, Dp)`` of the discrete plant (strictly proper, ``Dp = 0``).
    controller_tf : tuple of numpy.ndarray
        ``(b, a)`` of the discrete controller in powers of ``z^-1``.

    Returns
    -------
    tuple of numpy.ndarray
        ``(A, B, C, D)`` with state ``[plant state, controller state]``.

    """
    ap, bp, cp, dp = (np.atleast_2d(np.asarray(m, dtype=float)) for m in plant_ss)
    if np.any(dp != 0.0):
        raise ValueError('the plant model must be strictly proper (ZOH, Dp = 0)')
    b, a = controller_tf
    ac, bc, cc, dc = tf2ss(b, a)
    np_, nc = ap.shape[0], ac.shape[0]
    a_cl = np.zeros((np_ + nc, np_ + nc))
    a_cl[:np_, :np_] = ap - dc[0, 0] * bp @ cp
    a_cl[:np_, np_:] = bp @ cc
    a_cl[np_:, :np_] = -bc @ cp
    a_cl[np_:, np_:] = ac
    b_cl = np.vstack([bp, np.zeros((nc, 1))])
    c_cl = np.hstack([cp, np.zeros((1, nc))])
    return a_cl, b_cl, c_cl, np.zeros((1, 1))


class StateSpaceFilter:
    """
    A stable SISO state-space system applied to whole signals at C speed.

    The system is converted to second-order sections through its invariant
    zeros, poles and first Markov parameter (no transfer-function polynomials),
    and run with ``scipy.signal.sosfilt`` from a zero initial state.

    Parameters
    ----------
    a, b, c, d : numpy.ndarray
        Discrete state-space model, ``x[k+1] = a x[k] + b u[k]``,
        ``y[k] = c x[k] + d u[k]``; ``a`` must be stable.

    """

    def __init__(self, a, b, c, d):
        self.a = np.atleast_2d(np.asarray(a, dtype=float))
        self.b = np.atleast_2d(np.asarray(b, dtype=float)).reshape(-1, 1)
        self.c = np.atleast_2d(np.asarray(c, dtype=float)).reshape(1, -1)
        self.d = np.atleast_2d(np.asarray(d, dtype=float)).reshape(1, 1)
        self.spectral_radius = float(max(abs(eigvals(self.a))))
        if not self.spectral_radius < 1.0:
            raise ValueError(f'unstable system (spectral radius {self.spectral_radius:.6f})')
        zeros, poles, gain = _invariant_zpk(self.a, self.b, self.c, self.d)
        # zpk2sos pads the missing zeros at the origin, an advance by the relative
        # degree; apply() delays the output by as many samples to undo it.
        self.delay = len(poles) - len(zeros)
        self.sos = zpk2sos(zeros, poles, gain)

    @property
    def order(self):
        """Return the number of states."""
        return self.a.shape[0]

    def apply(self, x):
        """
        Zero-initial-state response along the last axis.

        Parameters
        ----------
        x : numpy.ndarray
            Input, shape ``(N,)`` or ``(n_signals, N)``.

        Returns
        -------
        numpy.ndarray
            Output, same shape.

        """
        x = np.asarray(x, dtype=float)
        if self.delay == 0:
            return sosfilt(self.sos, x, axis=-1)
        y = np.zeros_like(x)
        if x.shape[-1] <= self.delay:
            return y
        y[..., self.delay:] = sosfilt(self.sos, x[..., :x.shape[-1] - self.delay], axis=-1)
        return y

    def adjoint(self, y):
        """
        Transposed convolution matrix times ``y`` (eq. 1), by time reversal.

        Parameters
        ----------
        y : numpy.ndarray
            Signal, shape ``(N,)`` or ``(n_signals, N)``.

        Returns
        -------
        numpy.ndarray
            Same shape.

        """
        y = np.asarray(y, dtype=float)
        return self.apply(y[..., ::-1])[..., ::-1]

    def impulse_response(self, n):
        """First ``n`` Markov parameters ``h(0), h(1), ...``."""
        impulse = np.zeros(n)
        impulse[0] = 1.0
        return self.apply(impulse)


class ProcessSensitivity(StateSpaceFilter):
    """
    The model ``SP_hat`` as a linear operator on trial signals.

    ``apply`` gives ``SP_hat f`` [m] for f [A], ``adjoint`` gives ``SP_hat^T y``.

    Parameters
    ----------
    a, b, c, d : numpy.ndarray
        Discrete state-space model of SP_hat (SISO, stable, strictly proper).
    sample_time : float
        Ts [s].

    Attributes
    ----------
    gain_scale : float
        ``max_w |SP_hat(e^{jw})|`` [m/A], the H-infinity norm; an upper bound of
        the largest singular value of the lifted SP_hat for every N, used to
        scale the NOILC weights.

    """

    def __init__(self, a, b, c, d, sample_time):
        try:
            super().__init__(a, b, c, d)
        except ValueError as err:
            raise ValueError(f'the nominal closed loop is not usable: {err}; check the '
                             'controller gains and the nominal model') from None
        self.sample_time = float(sample_time)
        _, h = sosfreqz(self.sos, worN=np.linspace(0.0, np.pi, 16385))  # |e^{jw}| = 1
        self.gain_scale = float(np.max(np.abs(h)))

    @classmethod
    def from_models(cls, plant_params, gains, delay_samples=0):
        """
        Build SP_hat from a nominal plant and PID gains.

        Parameters
        ----------
        plant_params : wirebonder_ff.core.plant_parameters.PlantParameters
            Nominal model (mass, motor constant, damping, servo rate, flex mode).
        gains : wirebonder_ff.core.feedback.PidGains
            Feedback gains.
        delay_samples : int
            The loop delay d (``servo.delay_samples``): SP_hat includes z^-d.

        Returns
        -------
        ProcessSensitivity
            The operator.

        """
        ts = plant_params.sample_time
        plant = delayed_input(discrete_model(plant_params), delay_samples)
        ss = closed_loop_process_sensitivity(plant, pid_transfer_function(gains, ts))
        return cls(*ss, sample_time=ts)

    @classmethod
    def from_nominal(cls, model, gains, delay_samples=0):
        """
        Build SP_hat from a nominal model with any number of flexible modes.

        Parameters
        ----------
        model : wirebonder_ff.core.nominal.NominalModel
            Nominal model (rigid body times its mode factors) and servo rate.
        gains : wirebonder_ff.core.feedback.PidGains
            Feedback gains.
        delay_samples : int
            The loop delay d (``servo.delay_samples``): SP_hat includes z^-d.

        Returns
        -------
        ProcessSensitivity
            The operator; for a model without modes or with one it equals
            :meth:`from_models` of the same parameters.

        """
        ts = model.sample_time
        plant = delayed_input(model.discrete(), delay_samples)
        ss = closed_loop_process_sensitivity(plant, pid_transfer_function(gains, ts))
        return cls(*ss, sample_time=ts)


def _invariant_zpk(a, b, c, d):
    """
    Zeros, poles and gain of a SISO state-space model without polynomial round-off.

    The zeros are the finite generalised eigenvalues of the Rosenbrock pencil, the
    gain is the first nonzero Markov parameter; ``ss2zpk`` goes through the
    transfer-function coefficients, whose cancellation error is large when the
    gain is small (``SP_hat`` is of the order of 1e-5 m/A).
    """
    n = a.shape[0]
    if d[0, 0] != 0.0:
        # Biproper: the zeros are the poles of the inverse system.
        return eigvals(a - b @ c / d[0, 0]), eigvals(a), d[0, 0]
    cb = (c @ b)[0, 0]
    if abs(cb) > 1e-12 * np.linalg.norm(c) * np.linalg.norm(b):
        # Relative degree 1: the zeros are the eigenvalues of A restricted to the
        # kernel of C along B, i.e. the nonzero eigenvalues of (I - B C / CB) A
        # (one eigenvalue is exactly 0 and is dropped).
        proj = (np.eye(n) - b @ c / cb) @ a
        ev = eigvals(proj)
        ev = np.delete(ev, np.argmin(np.abs(ev)))
        return ev, eigvals(a), cb
    pencil_a = np.block([[a, b], [c, d]])
    pencil_e = np.zeros_like(pencil_a)
    pencil_e[:n, :n] = np.eye(n)
    zeros = eigvals(pencil_a, pencil_e)
    zeros = zeros[np.isfinite(zeros) & (np.abs(zeros) < 1e8)]
    gain = d[0, 0]
    power = b
    for _ in range(n + 1):
        if gain != 0.0:
            break
        gain = (c @ power)[0, 0]
        power = a @ power
    scale = max(np.max(np.abs(h)) for h in (c @ b, np.atleast_2d(gain)))
    if abs(gain) <= 1e-14 * scale:
        raise ValueError('SP_hat has no nonzero Markov parameter')
    return zeros, eigvals(a), gain
