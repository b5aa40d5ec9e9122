"""
Norm-optimal iterative learning control (paper eq. 8-9), exact in O(N).

The update

    f_{j+1} = argmin_f  we ||e_j - SP_hat (f - f_j)||^2 + wf ||f||^2

is the finite-horizon linear-quadratic tracking problem of the state-space model
of ``SP_hat`` with target ``b = e_j + SP_hat f_j`` and zero initial state. Its
exact solution is a backward Riccati / costate sweep and a forward state sweep.
The Riccati gains equal the stationary (DARE) gains to machine precision except
within a transient of ``L`` samples before the end of the trial, so the bulk of
both sweeps runs as LTI filters (``sosfilt``) and only the transient, and the
hand-over of the filter states, run in Python loops. Time and memory are O(N);
no N x N matrix is ever formed (the dense lifted solution exists only as the
oracle in the tests).

Weights: ``We = we I`` and ``Wf = wf I`` with ``wf = wf_relative * we *
gain_scale^2``, ``gain_scale = max_w |SP_hat|`` (an upper bound of the largest
singular value of the lifted SP_hat), so the update depends only on
``wf_relative``; absolute weights would have to track the 1e-10 m^2/A^2 scale of
``SP_hat^T SP_hat``.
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
    tol : float
        Relative accuracy at which a time-varying gain counts as stationary.

    """

    def __init__(self, sp, wf_relative, we=1.0, tol=1e-13):
        if not (np.isfinite(wf_relative) and wf_relative > 0.0):
            raise ValueError(f'wf_relative = {wf_relative!r} must be finite and > 0')
        if not (np.isfinite(we) and we > 0.0):
            raise ValueError(f'we = {we!r} must be finite and > 0')
        self.sp = sp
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
        k_dare = (b.T @ p_inf @ a + d.T @ c) / float((d.T @ d + lam + b.T @ p_inf @ b)[0, 0])
        rho = float(max(abs(eigvals(a - b @ k_dare))))
        if not rho < 1.0:
            raise ValueError('the stationary NOILC closed loop is not stable')
        # The time-varying gains from the end of the trial; their limit (to
        # machine precision) is the stationary gain used in the bulk.
        self._riccati_tail(tol, rho)
        a_cl = a - b @ self._k_inf
        self._a_cl = a_cl
        self.spectral_radius = float(max(abs(eigvals(a_cl))))
        # Backward bulk filter (in reversed time): state s_{k+1} -> s_k.
        self._backward = StateSpaceFilter(a_cl.T, (c - d @ self._k_inf).T,
                                          b.T / self._r_inf, d / self._r_inf)
        # Forward bulk filter: input g_k, output f_k = -K x_k + g_k.
        self._forward = StateSpaceFilter(a_cl, b, -self._k_inf, np.ones((1, 1)))
        # Modal form of a_cl for the free responses and the hand-over state.
        lam_cl, vec = np.linalg.eig(a_cl)
        self._modes = lam_cl
        self._modal_v = vec
        self._modal_vinv = np.linalg.inv(vec)
        modal_cond = max(np.linalg.cond(vec), 1.0)
        # Samples after which a free response of a_cl has decayed below eps.
        self.decay = int(np.ceil(np.log(1e-17 / modal_cond)
                                 / np.log(self.spectral_radius))) + 1

    @property
    def transient(self):
        """Length L of the end transient with time-varying gains [samples]."""
        return len(self._tail_r)

    def _riccati_tail(self, tol, rho, max_steps=5_000_000):
        """
        Time-varying gains from the end until they are stationary.

        The recursion converges like ``rho^(2 m)``; it stops when the remaining
        distance to the limit, bounded by ``step / (1 - rho^2)``, is below
        ``tol`` relative. The last gain becomes the stationary gain.
        """
        a, b, c, d, lam = self._a, self._b, self._c, self._d, self._lam
        q = c.T @ c
        p = np.zeros_like(a)
        gains, rs = [], []  # entry i belongs to sample N - 1 - i
        k_prev = None
        contraction = max(1.0 - rho ** 2, 1e-300)
        for _ in range(max_steps):
            r = float((d.T @ d + lam + b.T @ p @ b)[0, 0])
            k = (b.T @ p @ a + d.T @ c) / r
            if k_prev is not None:
                step = np.linalg.norm(k - k_prev)
                if step <= tol * contraction * np.linalg.norm(k):
                    break
            gains.append(k[0])
            rs.append(r)
            k_prev = k
            p = q + a.T @ p @ (a - b @ k) - (c.T @ d) @ k
            p = 0.5 * (p + p.T)
        else:
            raise RuntimeError('the Riccati recursion did not reach its stationary gain')
        self._k_inf = k
        self._r_inf = r
        self._tail_k = np.array(gains)                      # (L, n)
        self._tail_r = np.array(rs)                         # (L,)
        # Per-sample closed-loop matrices of the backward costate sweep.
        self._tail_acl_t = np.transpose(
            a[None, :, :] - b[None, :, :] * self._tail_k[:, None, :], (0, 2, 1))
        self._tail_ccl = c[0][None, :] - d[0, 0] * self._tail_k

    def _modal_powers(self, length):
        """``modes[i] ** m`` for m = 0 .. length-1, shape (n, length)."""
        m = np.arange(length)
        return np.exp(np.log(self._modes.astype(complex))[:, None] * m[None, :])

    def solve(self, target):
        """
        ``argmin_f ||target - SP_hat f||^2 + (wf/we) ||f||^2`` for one trial.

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
        a, b_col, d0 = self._a, self._b[:, 0], self._d[0, 0]
        n_tail = min(self.transient, n_samples)
        kb = n_samples - n_tail  # samples 0 .. kb-1 form the bulk
        g = np.empty(n_samples)
        # Backward sweep over the transient (exact, time-varying gains).
        s = np.zeros(a.shape[0])
        acl_t, ccl, rs = self._tail_acl_t, self._tail_ccl, self._tail_r
        for i in range(n_tail):
            k_idx = n_samples - 1 - i
            g[k_idx] = (d0 * bt[k_idx] + b_col @ s) / rs[i]
            s = acl_t[i] @ s + ccl[i] * bt[k_idx]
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
        x = np.zeros(a.shape[0])
        if kb > 0:
            f[:kb] = self._forward.apply(g[:kb])
            # Hand-over state x_kb = sum_m a_cl^m B g_(kb-1-m), modal, truncated
            # where a_cl^m has decayed below eps.
            weights = self._modal_vinv @ b_col
            sums = powers @ g[kb - 1:kb - 1 - free_len:-1] if kb > free_len else \
                powers @ g[kb - 1::-1]
            x = np.real(self._modal_v @ (weights * sums))
        ks = self._tail_k
        for k_idx in range(kb, n_samples):
            f_k = g[k_idx] - ks[n_samples - 1 - k_idx] @ x
            f[k_idx] = f_k
            x = a @ x + b_col * f_k
        return f

    def update(self, error, feedforward):
        """
        One NOILC trial update (eq. 8-9).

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
                             transient=min(self.transient, e.shape[0]))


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
