"""
Dense oracles: lifted (N x N) operators and plain-loop reference solutions.

This module is for the tests and the benchmarks only and is never used by the nodes
or the learner: everything here costs O(N^2) memory and O(N^2) to O(N^3) time
(dense Toeplitz matrices, Cholesky and LU solves) or runs as a plain Python loop,
so it is only meant for trials of a few thousand samples. The lifted matrices are
built from Markov parameters computed by iterating the state-space model directly,
so they share no code with the sosfilt- and scan-based operators of
:mod:`wirebonder_ff.core`, which they check.
"""

import numpy as np
from scipy.linalg import cho_factor, cho_solve, toeplitz

__all__ = ['markov_parameters', 'lifted', 'lifted_sp', 'end_weights', 'dense_noilc',
           'lifted_noilc', 'lq_tracking_loop', 'plain_scan']


def markov_parameters(a, b, c, d, n):
    """
    Return the Markov parameters of a single-input single-output state space.

    Parameters
    ----------
    a, b, c, d : array_like
        State-space matrices.
    n : int
        Number of parameters.

    Returns
    -------
    numpy.ndarray
        ``h(0) = D``, ``h(k) = C A^(k-1) B`` for k = 1 .. n-1 (by iteration), shape ``(n,)``.

    """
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
    """Return the lower-triangular Toeplitz convolution matrix of ``h(0 .. N-1)``."""
    return toeplitz(h, np.zeros(len(h)))


def lifted_sp(sp, n):
    """Return the lifted (n x n) matrix of an operator with attributes ``a, b, c, d``."""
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


def dense_noilc(g, b, wf, we, w, gram=None, step=None):
    """
    Return ``f = (we G^T G + wf diag(w))^-1 we G^T b`` (normal equations, rescaled).

    ``gram`` may pass a precomputed ``G^T G`` (the same for every weight);
    ``step = (mu, f_j)`` adds the penalty ``(f - f_j)^T diag(mu) (f - f_j)`` (``mu``
    in the units of ``wf``).
    """
    scale = np.max(np.abs(g)) or 1.0  # any scale of G keeps the numbers O(1)
    gs = g / scale
    gram = gs.T @ gs if gram is None else gram / scale ** 2
    lhs = we * gram + (wf / scale ** 2) * np.diag(w)
    rhs = we * gs.T @ (b / scale)
    if step is not None:
        mu, f_j = (np.asarray(x, dtype=float) for x in step)
        lhs = lhs + np.diag(mu) / scale ** 2
        rhs = rhs + mu * f_j / scale ** 2
    return np.linalg.solve(lhs, rhs)


def lifted_noilc(solver, error, feedforward):
    """
    Solve the NOILC update of a solver densely in lifted form (small N only).

    ``f = argmin we ||b - G f||^2 + wf f^T W f`` with ``b = e + G f_j``, G the lower
    triangular Toeplitz matrix of the Markov parameters of the solver's SP_hat and
    ``W = diag(w)``, ``w = 1`` except over the last ``end_samples`` samples, where
    it is the solver's ``window_weights()`` (``end_weight``, ramped in), exactly as
    the solver defines the weights. In the scaled form
    ``(Gs^T Gs + lam W) f = Gs^T bs`` (``Gs = G / sigma``, ``bs = b / sigma``,
    ``lam = wf / (we sigma^2)``), solved by Cholesky with two steps of iterative
    refinement on the residual of the stacked least-squares problem
    ``[Gs; sqrt(lam W)] f = [bs; 0]`` (corrected semi-normal equations: as accurate
    as a QR solution, about 1e-12 relative here, at a fraction of its time).

    Parameters
    ----------
    solver : wirebonder_ff.core.noilc.NoilcSolver
        The solver whose problem is solved.
    error, feedforward : numpy.ndarray
        e_j [m] and f_j [A], shape ``(N,)``.

    Returns
    -------
    numpy.ndarray
        f_{j+1} [A].

    """
    e = np.asarray(error, dtype=float)
    f_j = np.asarray(feedforward, dtype=float)
    n = e.size
    g = lifted_sp(solver.sp, n)
    sigma = solver.sp.gain_scale
    w = np.ones(n)
    if solver.end_samples:
        window = solver.window_weights() if hasattr(solver, 'window_weights') else \
            np.full(solver.end_samples, solver.end_weight)
        w[max(n - window.size, 0):] = window[max(window.size - n, 0):]
    lam = solver.wf / (solver.we * sigma ** 2)
    gs = g / sigma
    bs = (e + g @ f_j) / sigma
    factor = cho_factor(gs.T @ gs + np.diag(lam * w))
    f = cho_solve(factor, gs.T @ bs)
    for _ in range(2):
        f += cho_solve(factor, gs.T @ (bs - gs @ f) - lam * w * f)
    return f


def lq_tracking_loop(a, b, c, d, target, lam):
    """
    Solve finite-horizon LQ tracking by the textbook recursions, one plain loop per sweep.

    Minimises ``sum_k (target_k - C x_k - D f_k)^2 + lam_k f_k^2`` subject to
    ``x_(k+1) = A x_k + B f_k``, ``x_0 = 0``: backward Riccati recursion from
    ``P_N = 0`` with time-varying gains, costate sweep from ``s_N = 0``, then the
    forward state sweep. O(N) time, O(N n) memory. The time-invariant case of the
    friction-aware NOILC's recursion (:func:`wirebonder_ff.core.friction.ltv_tracking`,
    one level), which the O(N) NOILC solver does not use.
    """
    from .core.friction import ltv_tracking
    a = np.atleast_2d(np.asarray(a, dtype=float))
    target = np.asarray(target, dtype=float)
    lam = np.broadcast_to(np.asarray(lam, dtype=float), target.shape)
    return ltv_tracking(a[None], np.zeros(target.size, dtype=int),
                        np.asarray(b, dtype=float).reshape(-1),
                        np.asarray(c, dtype=float).reshape(-1),
                        float(np.asarray(d, dtype=float).reshape(-1)[0]), target, lam)


def plain_scan(ms, w, z0):
    """Return the states ``z_t`` (before step t) of ``z_(t+1) = M_t z_t + w_t``, and ``z_T``."""
    z = np.asarray(z0, dtype=float).copy()
    out = np.empty_like(w)
    for t in range(w.shape[0]):
        out[t] = z
        z = ms[t] @ z + w[t]
    return out, z
