"""
Norm-optimal iterative learning control (paper eq. 8-9), exact in O(N).

The update

    f_{j+1} = argmin_f  we ||e_j - SP_hat (f - f_j)||^2 + wf ||f||^2

is the finite-horizon linear-quadratic tracking problem of the state-space model
of ``SP_hat`` with target ``b = e_j + SP_hat f_j`` and zero initial state. Its
exact solution is a backward Riccati / costate sweep and a forward state sweep.
The Riccati gains equal the stationary (DARE) gains to machine precision except
within a transient of ``L`` samples before the end of the trial, so the bulk of
both sweeps runs as LTI filters (``sosfilt``) and only the transient is
time-varying. The transient can be long (``SP_hat`` has a zero at ``z = 1`` from
the integrator of C, so the optimal closed loop has a mode near 1 when wf is
small): its gains come from the closed-form solution of the Riccati difference
equation around the stationary one, ``P_m = P_inf + Delta_m`` with
``Delta_m = A_cl^mT (Delta_0^-1 + G_m)^-1 A_cl^m`` and ``G_m`` a partial
Lyapunov sum (evaluated in the modal basis of ``A_cl``), and its two linear
time-varying sweeps run as chunked scans vectorised over chunks. Time and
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
    time-varying gains of the end transient; :meth:`update` then costs O(N) for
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
    tol : float
        Relative accuracy at which a time-varying gain counts as stationary.

    """

    def __init__(self, sp, wf_relative, we=1.0, end_samples=0, end_weight=1e6, ramp_samples=0,
                 tol=1e-13):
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
        self._riccati_tail(tol)

    @property
    def transient(self):
        """Length L of the end transient with time-varying gains [samples]."""
        self._extend_tail(np.inf)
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

    def _riccati_tail(self, tol):
        """
        Start the time-varying gains from the end of the trial (lazily extended).

        Entry ``i`` belongs to sample ``N - 1 - i`` and uses ``P_(N-i)``. The
        raised-weight end window is iterated here; after it the closed form
        around the stationary solution gives the gains in vectorised blocks
        (:meth:`_extend_tail`), only as far as a trial needs them, until
        ``|K_i - K_inf| <= tol |K_inf|`` for good.
        """
        a, b, lam = self._a, self._b, self._lam
        p = np.zeros_like(a)
        gains, rs = [], []
        for w in self.window_weights()[::-1]:
            p, k, r = self._riccati_step(p, lam * w)
            gains.append(k)
            rs.append(r)
        self._tol = tol
        self._y0 = np.linalg.inv(p - self._p_inf)
        modes, vinv = self._modes, self._modal_vinv
        self._w_modal = vinv @ (b @ b.T / self._r_inf) @ vinv.T / (
            1.0 - modes[:, None] * modes[None, :])
        self._tail_done = False
        self._closed_form_start = 0
        self._set_tail(np.array(gains).reshape(-1, a.shape[0]), np.array(rs))

    def _set_tail(self, gains, rs):
        c, d = self._c, self._d
        self._tail_k = gains                                 # (L, n)
        self._tail_r = rs                                    # (L,)
        self._tail_ccl = c[0][None, :] - d[0, 0] * gains

    def _extend_tail(self, needed, max_length=50_000_000):
        """Compute tail gains until ``needed`` entries exist or the gains are stationary."""
        a, b, c, d = self._a, self._b, self._c, self._d
        v, vinv, modes = self._modal_v, self._modal_vinv, self._modes
        k_norm = np.linalg.norm(self._k_inf)
        dd = float((d.T @ d)[0, 0]) + self._lam
        log_modes = np.log(modes.astype(complex))
        while not self._tail_done and len(self._tail_r) < needed:
            start = self._closed_form_start
            block = min(max(4096, start), 262144)
            m = np.arange(start, start + block)
            pw = np.exp(log_modes[None, :] * m[:, None])                       # (B, n)
            a_m = (v[None] * pw[:, None, :]) @ vinv                              # A_cl^m
            g_m = v[None] @ (self._w_modal[None]
                             * (1.0 - pw[:, :, None] * pw[:, None, :])) @ v.T[None]
            inner = np.linalg.inv(self._y0[None] + g_m)
            delta = np.real(np.swapaxes(a_m, 1, 2) @ inner @ a_m)
            p_m = self._p_inf[None] + 0.5 * (delta + np.transpose(delta, (0, 2, 1)))
            pb = p_m @ b[:, 0]                                                  # (B, n)
            r_m = dd + pb @ b[:, 0]
            k_m = (pb @ a + (d.T @ c)[0][None]) / r_m[:, None]
            off = np.linalg.norm(k_m - self._k_inf, axis=1) > self._tol * k_norm
            if not off[-block // 4:].any():
                keep = int(np.nonzero(off)[0][-1]) + 2 if off.any() else 1
                k_m, r_m = k_m[:keep], r_m[:keep]
                self._tail_done = True
            self._set_tail(np.concatenate([self._tail_k, k_m]),
                           np.concatenate([self._tail_r, r_m]))
            self._closed_form_start = start + block
            if start > max_length:
                raise RuntimeError('the Riccati recursion did not reach its stationary gain')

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
        self._extend_tail(n_samples)
        n_tail = min(len(self._tail_r), n_samples)
        kb = n_samples - n_tail  # samples 0 .. kb-1 form the bulk
        g = np.empty(n_samples)
        # Backward sweep over the transient (exact, time-varying gains).
        g_tail_rev, s = self._backward_tail(bt[::-1][:n_tail])
        g[kb:] = g_tail_rev[::-1]
        free_len = min(kb, self.decay)
        powers = self._modal_powers(free_len) if kb > 0 else None
        if kb > 0:
            # Backward bulk: zero-state response in reversed time plus the free
            # response of the hand-over state s_kb (modal form of a_cl^T).
            rev = self._backward.apply(bt[kb - 1::-1])
            # a_cl^T = V^-T diag(modes) V^T
            left = (b_col / self._r_inf) @ self._modal_vinv.T
            right = self._modal_v.T @ s
            rev[:free_len] += np.real((left * right) @ powers)
            g[kb - 1::-1] = rev
        f = np.empty(n_samples)
        x = np.zeros(self._a.shape[0])
        if kb > 0:
            f[:kb] = self._forward.apply(g[:kb])
            # Hand-over state x_kb = sum_m a_cl^m B g_(kb-1-m), modal, truncated
            # where a_cl^m has decayed below eps.
            weights = self._modal_vinv @ b_col
            sums = powers @ g[kb - 1::-1][:free_len]
            x = np.real(self._modal_v @ (weights * sums))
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
