"""
Norm-optimal iterative learning control (paper eq. 8-9), exact in O(N).

The update

    f_{j+1} = argmin_f  we ||e_j - SP_hat (f - f_j)||^2 + wf ||f||^2

is the finite-horizon linear-quadratic tracking problem of the state-space model
of ``SP_hat`` with target ``b = e_j + SP_hat f_j`` and zero initial state. Its
exact solution is a backward Riccati / costate sweep and a forward state sweep.
Before the raised-weight end window the exact problem is time-invariant, so the
bulk of both sweeps runs as LTI filters with the stationary (DARE) gains
(``sosfilt``); the window runs with its exact time-varying gains (a chunked scan,
vectorised over chunks). The exact finite-horizon gains before the window only
approach the stationary ones slowly (``SP_hat`` has a zero at ``z = 1`` from the
integrator of C, so the optimal loop has a mode near 1 when wf is small: ~5e5
samples at the default weight), but they are never formed: with
``P_k = P_inf + Delta_k`` and the closed-form solution of the Riccati
difference equation, the exact costate at the hand-over differs from the
stationary sweep's by ``-Delta_0 x*``, found from one n x n solve. Time and
memory are O(N); no N x N matrix is ever formed (the dense lifted solution
exists only as the oracle in the tests).

Weights: ``We = we I`` and ``Wf = wf diag(w_k)`` with ``wf = wf_relative * we *
gain_scale^2``, ``gain_scale = max_w |SP_hat|`` (an upper bound of the largest
singular value of the lifted SP_hat), so the update depends only on
``wf_relative``; absolute weights would have to track the 1e-10 m^2/A^2 scale of
``SP_hat^T SP_hat``. ``w_k = 1`` except over the last ``end_samples`` samples
(the settle at rest after the last move), where ``w_k = end_weight`` keeps f at
zero: a feedforward there cannot reduce the error of this trial but leaves the
loop in a different state for the next one, whose start then does not repeat.
"""

from dataclasses import dataclass

import numpy as np
from scipy.linalg import eigvals, solve_discrete_are

from .sensitivity import StateSpaceFilter

__all__ = ['NoilcSolution', 'NoilcSolver', 'noilc_update']


@dataclass
class NoilcSolution:
    """
    Result of one NOILC update.

    Attributes
    ----------
    f : numpy.ndarray
        The next feedforward f_{j+1} [A], shape ``(N,)``.
    predicted_error : numpy.ndarray
        ``e_j - SP_hat (f_{j+1} - f_j)`` [m], the model's prediction of e_{j+1}.
    transient : int
        Length L of the end transient solved with time-varying gains [samples].

    """

    f: np.ndarray
    predicted_error: np.ndarray
    transient: int


class NoilcSolver:
    """
    The NOILC learning operator for one model ``SP_hat`` and weights.

    Precomputes the stationary Riccati solution, the two bulk filters and the
    time-varying gains of the end window; :meth:`update` then costs O(N) for
    every trial length N.

    Parameters
    ----------
    sp : wirebonder_ff.core.sensitivity.ProcessSensitivity
        The model SP_hat.
    wf_relative : float
        Robustness weight relative to ``we * gain_scale^2``, > 0.
    we : float
        Error weight, > 0 (only the ratio to wf matters).
    end_samples : int
        Number of samples at the end of the trial with the raised weight.
    end_weight : float
        Factor on wf over those samples, >= 1.
    ramp_samples : int
        The factor rises geometrically from 1 to ``end_weight`` over the first
        ``ramp_samples`` samples of the window (a step invites large f in the
        last free samples, which a mismatched model then mispredicts).

    """

    def __init__(self, sp, wf_relative, we=1.0, end_samples=0, end_weight=1e6, ramp_samples=0):
        if not (np.isfinite(wf_relative) and wf_relative > 0.0):
            raise ValueError(f'wf_relative = {wf_relative!r} must be finite and > 0')
        if not (np.isfinite(we) and we > 0.0):
            raise ValueError(f'we = {we!r} must be finite and > 0')
        if end_samples < 0 or not end_weight >= 1.0:
            raise ValueError('end_samples must be >= 0 and end_weight >= 1')
        self.sp = sp
        self.end_samples = int(end_samples)
        self.end_weight = float(end_weight)
        self.ramp_samples = min(max(int(ramp_samples), 0), self.end_samples)
        self.wf_relative = float(wf_relative)
        self.we = float(we)
        self.wf = self.wf_relative * self.we * sp.gain_scale ** 2
        # Scaled problem: cost / (we * sigma^2) with b~ = b / sigma, C~ = C / sigma.
        self._sigma = sp.gain_scale
        a, b = sp.a, sp.b
        c, d = sp.c / self._sigma, sp.d / self._sigma
        lam = self.wf_relative
        self._a, self._b, self._c, self._d, self._lam = a, b, c, d, lam
        q = c.T @ c
        p_inf = solve_discrete_are(a, b, q, d.T @ d + lam, s=c.T @ d)
        self._p_inf = 0.5 * (p_inf + p_inf.T)
        self._r_inf = float((d.T @ d + lam + b.T @ self._p_inf @ b)[0, 0])
        self._k_inf = (b.T @ self._p_inf @ a + d.T @ c) / self._r_inf
        a_cl = a - b @ self._k_inf
        self._a_cl = a_cl
        self.spectral_radius = float(max(abs(eigvals(a_cl))))
        if not self.spectral_radius < 1.0:
            raise ValueError('the stationary NOILC closed loop is not stable')
        # Modal form of a_cl (free responses, hand-over state, Riccati tail).
        lam_cl, vec = np.linalg.eig(a_cl)
        self._modes = lam_cl
        self._modal_v = vec
        self._modal_vinv = np.linalg.inv(vec)
        modal_cond = max(np.linalg.cond(vec), 1.0)
        # Samples after which a free response of a_cl has decayed below eps.
        self.decay = int(np.ceil(np.log(1e-17 / modal_cond)
                                 / np.log(self.spectral_radius))) + 1
        # Backward bulk filter (in reversed time): state s_{k+1} -> s_k.
        self._backward = StateSpaceFilter(a_cl.T, (c - d @ self._k_inf).T,
                                          b.T / self._r_inf, d / self._r_inf)
        # Forward bulk filter: input g_k, output f_k = -K x_k + g_k.
        self._forward = StateSpaceFilter(a_cl, b, -self._k_inf, np.ones((1, 1)))
        self._riccati_tail()

    @property
    def transient(self):
        """Length L of the end window solved with time-varying gains [samples]."""
        return len(self._tail_r)

    def window_weights(self):
        """
        Return the factors on wf over the end window, in time order.

        Returns
        -------
        numpy.ndarray
            Shape ``(end_samples,)``; the trial's weight ``w_k`` is 1 before the
            window and these values in its last ``end_samples`` samples.

        """
        w = np.full(self.end_samples, self.end_weight)
        ramp = self.ramp_samples
        if ramp:
            w[:ramp] = self.end_weight ** (np.arange(1, ramp + 1) / ramp)
        return w

    def _riccati_step(self, p, lam_i):
        a, b, c, d = self._a, self._b, self._c, self._d
        r = float((d.T @ d + lam_i + b.T @ p @ b)[0, 0])
        k = (b.T @ p @ a + d.T @ c) / r
        p = c.T @ c + a.T @ p @ (a - b @ k) - (c.T @ d) @ k
        return 0.5 * (p + p.T), k[0], r

    def _riccati_tail(self):
        """
        Time-varying gains over the end window (entry ``i``: sample ``N - 1 - i``).

        Only the raised-weight window is time-varying in its weights; before it
        the exact gains converge to the stationary ones only slowly (the mode of
        ``A_cl`` near 1), but they need not be formed: :meth:`solve` runs the
        stationary sweeps there and corrects the hand-over costate exactly
        (:meth:`_handover_correction`).
        """
        a, b, c, d, lam = self._a, self._b, self._c, self._d, self._lam
        p = np.zeros_like(a)
        gains, rs = [], []
        for w in self.window_weights()[::-1]:
            p, k, r = self._riccati_step(p, lam * w)
            gains.append(k)
            rs.append(r)
        n = a.shape[0]
        self._tail_k = np.array(gains).reshape(-1, n)        # (L, n)
        self._tail_r = np.array(rs)                          # (L,)
        self._tail_ccl = c[0][None, :] - d[0, 0] * self._tail_k
        # Riccati solution at the window's start minus the stationary one.
        self._delta0 = p - self._p_inf
        vinv = self._modal_vinv
        self._w_modal = vinv @ (b @ b.T / self._r_inf) @ vinv.T
        self._prod = self._modes[:, None] * self._modes[None, :]

    def _gram(self, m):
        """``T_m = sum_(j<m) A_cl^j (B B^T / R) A_cl^jT`` in closed form (modal basis)."""
        inner = self._w_modal * (1.0 - self._prod ** m) / (1.0 - self._prod)
        return np.real(self._modal_v @ inner @ self._modal_v.T)

    def _modal_powers(self, length):
        """``modes[i] ** m`` for m = 0 .. length-1, shape (n, length)."""
        m = np.arange(length)
        return np.exp(np.log(self._modes.astype(complex))[:, None] * m[None, :])

    def _backward_tail(self, beta):
        """Costate sweep over the tail; ``beta[i]`` is b~ of sample N-1-i."""
        length = beta.shape[0]
        a, b_col = self._a, self._b[:, 0]
        ks = self._tail_k[:length]

        def apply(t, z):  # A_cl,t^T z = A^T z - K_t^T (B^T z); z is (C, m, n)
            return z @ a - ks[t][:, None, :] * (z @ b_col)[:, :, None]

        w = self._tail_ccl[:length] * beta[:, None]
        states, s_end = _chunked_scan(apply, w, np.zeros(a.shape[0]))
        g = (self._d[0, 0] * beta + states @ b_col) / self._tail_r[:length]
        return g, s_end

    def _forward_tail(self, g_tail, x0):
        """State sweep over the tail; ``g_tail[j]`` belongs to sample kb + j."""
        length = g_tail.shape[0]
        a, b_col = self._a, self._b[:, 0]
        ks = self._tail_k[:length][::-1]  # gain of sample kb + j

        def apply(t, z):  # (A - B K_t) z; z is (C, m, n)
            return z @ a.T - b_col * np.einsum('cmn,cn->cm', z, ks[t])[:, :, None]

        w = g_tail[:, None] * b_col[None, :]
        states, _ = _chunked_scan(apply, w, x0)
        return g_tail - np.einsum('jn,jn->j', states, ks)

    def solve(self, target):
        """
        ``argmin_f ||target - SP_hat f||^2 + (wf/we) ||f||_W^2`` for one trial.

        The end window runs with its exact time-varying gains; the bulk before
        it with the stationary filters. The exact finite-horizon costate at the
        hand-over differs from the stationary sweep's by ``-Delta_0 x*``, where
        ``Delta_0 = P_window - P_inf`` and ``x*`` is the exact state at the
        hand-over: ``x* = (I + T_kb Delta_0)^-1 x_0`` with ``x_0`` the state the
        uncorrected sweeps give and ``T_kb`` the closed-loop Gramian sum over
        the bulk (it follows from ``P_k = P_inf + Delta_k`` and the closed-form
        Riccati difference solution). One n x n solve; nothing long in Python.

        Parameters
        ----------
        target : numpy.ndarray
            b [m], shape ``(N,)``.

        Returns
        -------
        numpy.ndarray
            f [A], shape ``(N,)``.

        """
        bt = np.asarray(target, dtype=float) / self._sigma
        n_samples = bt.shape[0]
        b_col = self._b[:, 0]
        n_tail = min(len(self._tail_r), n_samples)
        kb = n_samples - n_tail  # samples 0 .. kb-1 form the bulk
        g = np.empty(n_samples)
        f = np.empty(n_samples)
        # Backward sweep over the end window (exact, time-varying gains).
        g_tail_rev, s_window = self._backward_tail(bt[::-1][:n_tail])
        g[kb:] = g_tail_rev[::-1]
        x = np.zeros(self._a.shape[0])
        if kb > 0:
            free_len = min(kb, self.decay)
            powers = self._modal_powers(free_len)
            zero_state = self._backward.apply(bt[kb - 1::-1])
            left = (b_col / self._r_inf) @ self._modal_vinv.T
            weights = self._modal_vinv @ b_col

            def bulk(s):
                # Backward bulk in reversed time from hand-over costate s (free
                # response in the modal form of a_cl^T = V^-T diag V^T), and the
                # forward hand-over state x_kb = sum_m a_cl^m B g_(kb-1-m).
                rev = zero_state.copy()
                rev[:free_len] += np.real((left * (self._modal_v.T @ s)) @ powers)
                sums = powers @ rev[:free_len]
                return rev, np.real(self._modal_v @ (weights * sums))

            _, x0 = bulk(s_window)
            d0 = self._delta0
            x_star = np.linalg.solve(np.eye(x0.size) + self._gram(kb) @ d0, x0)
            rev, x = bulk(s_window - d0 @ x_star)
            g[kb - 1::-1] = rev
            f[:kb] = self._forward.apply(g[:kb])
        f[kb:] = self._forward_tail(g[kb:], x)
        return f

    def update(self, error, feedforward):
        """
        Compute the next trial's feedforward (eq. 8-9).

        Parameters
        ----------
        error : numpy.ndarray
            Measured error e_j [m], shape ``(N,)``.
        feedforward : numpy.ndarray
            Feedforward f_j of that trial [A], shape ``(N,)``.

        Returns
        -------
        NoilcSolution
            f_{j+1} and the predicted error.

        """
        e = np.asarray(error, dtype=float)
        f_j = np.asarray(feedforward, dtype=float)
        if e.ndim != 1 or e.shape != f_j.shape:
            raise ValueError(f'error {e.shape} and feedforward {f_j.shape} must be 1-D '
                             'of equal length')
        if not (np.all(np.isfinite(e)) and np.all(np.isfinite(f_j))):
            raise ValueError('error and feedforward must be finite')
        f_next = self.solve(e + self.sp.apply(f_j))
        predicted = e - self.sp.apply(f_next - f_j)
        return NoilcSolution(f=f_next, predicted_error=predicted,
                             transient=min(len(self._tail_r), e.shape[0]))


def noilc_update(sp, error, feedforward, wf_relative, we=1.0):
    """
    One NOILC update with a freshly built solver (see :class:`NoilcSolver`).

    Parameters
    ----------
    sp : wirebonder_ff.core.sensitivity.ProcessSensitivity
        The model SP_hat.
    error, feedforward : numpy.ndarray
        e_j [m] and f_j [A] of the last trial.
    wf_relative : float
        Robustness weight relative to ``we * gain_scale^2``.
    we : float
        Error weight.

    Returns
    -------
    numpy.ndarray
        f_{j+1} [A].

    """
    return NoilcSolver(sp, wf_relative, we).update(error, feedforward).f


def _chunked_scan(apply, w, z0, chunk=None):
    """
    States of the linear time-varying recursion ``z_(t+1) = M_t z_t + w_t``.

    The T steps are cut into chunks; a first pass runs all chunks at once from
    zero (vectorised over chunks) and composes each chunk's transition, a short
    sequential pass chains the chunk start states, and a second vectorised pass
    replays every chunk from its true start state. Same arithmetic as the plain
    loop, in O(T) work with O(sqrt(T)) Python steps.

    Parameters
    ----------
    apply : callable
        ``apply(t, z)``: ``M_t z`` for an index array ``t`` of shape ``(C,)`` and
        states ``z`` of shape ``(C, m, n)`` (m vectors per chunk).
    w : numpy.ndarray
        Inputs, shape ``(T, n)``.
    z0 : numpy.ndarray
        Initial state, shape ``(n,)``.
    chunk : int, optional
        Chunk length (default about ``sqrt(T)``).

    Returns
    -------
    states : numpy.ndarray
        ``z_t`` for t = 0 .. T-1 (the state before step t), shape ``(T, n)``.
    z_end : numpy.ndarray
        ``z_T``.

    """
    steps, n = w.shape
    if steps == 0:
        return np.zeros((0, n)), np.asarray(z0, dtype=float)
    chunk = chunk or max(int(np.sqrt(steps)), 1)
    n_chunks = -(-steps // chunk)
    padded = n_chunks * chunk
    idx = np.minimum(np.arange(padded), steps - 1).reshape(n_chunks, chunk)
    valid = (np.arange(padded) < steps).reshape(n_chunks, chunk)
    w_pad = np.zeros((padded, n))
    w_pad[:steps] = w
    w_pad = w_pad.reshape(n_chunks, chunk, n)
    z = np.zeros((n_chunks, 1, n))
    phi = np.broadcast_to(np.eye(n), (n_chunks, n, n)).copy()  # row m: image of e_m
    for p in range(chunk):
        t = idx[:, p]
        ok = valid[:, p][:, None, None]
        z = np.where(ok, apply(t, z) + w_pad[:, p, None, :], z)
        phi = np.where(ok, apply(t, phi), phi)
    starts = np.empty((n_chunks, 1, n))
    state = np.asarray(z0, dtype=float)
    for ci in range(n_chunks):
        starts[ci, 0] = state
        state = phi[ci].T @ state + z[ci, 0]
    out = np.empty((n_chunks, chunk, n))
    z = starts
    for p in range(chunk):
        out[:, p] = z[:, 0]
        z = apply(idx[:, p], z) + w_pad[:, p, None, :]
    return out.reshape(padded, n)[:steps], state
