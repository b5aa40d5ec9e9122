"""
The feedforward bases: finite differences of the reference and the operator.

Feedforward operator (paper eq. 12), one implementation used by the controller,
the fit and ILC-BF alike (:func:`feedforward_operator` on the rows of
:func:`feedforward_basis`)::

    F(theta) r = theta1 * v(r) + theta2 * a(r)

``v`` and ``a`` are finite differences of r centred on the zero-order-hold
interval ``[t_k, t_k+1]`` of the command they feed, i.e. with the preview that
matches the plant's ZOH delay of half a sample::

    v_k = (r_k+1 - r_k) / Ts
    a_k = (-r_k+3 + 7 r_k+2 - 6 r_k+1 - 6 r_k + 7 r_k-1 - r_k-2) / (8 Ts^2)

``a`` is the second difference ``(1 - z^-1)^2 / Ts^2`` averaged over the two
shifts around ``k + 1/2`` and corrected for the ZOH to fourth order: for a ZOH
double integrator its frequency response equals the exact inverse times
``1 + O((w Ts)^4)`` (a plain integer shift leaves a half-sample phase error, and
the two-shift average a gain error ``cos^2(w Ts / 2)``). The reference is
extended by its end values, so a trial that starts and ends at rest needs no
samples outside it. :data:`BASES` names every basis (the jerk and snap stencils
and a smoothed Coulomb sign besides), :func:`validate_bases` checks a selection.
"""

import math

import numpy as np

__all__ = ['BASES', 'DEFAULT_BASES', 'COULOMB_VELOCITY', 'RIPPLE_BASES', 'RIPPLE_PERIOD',
           'RIPPLE_FLOOR', 'feedforward_basis', 'validate_bases', 'feedforward_operator',
           'operator_jacobian']


_ACCEL_TAPS = np.array([-1.0, 7.0, -6.0, -6.0, 7.0, -1.0]) / 8.0  # r_k+3 ... r_k-2


_JERK_TAPS = np.array([-1.0, 11.0, -28.0, 28.0, -11.0, 1.0]) / 6.0  # r_k+3 ... r_k-2


_SNAP_TAPS = np.array([-1.0, 8.0, -18.0, 11.0, 11.0, -18.0, 8.0, -1.0]) / 6.0  # r_k+4 .. r_k-3


# name: (taps, index of the first tap relative to k, derivative order)
_STENCILS = {'acceleration': (_ACCEL_TAPS, 3, 2), 'jerk': (_JERK_TAPS, 3, 3),
             'snap': (_SNAP_TAPS, 4, 4)}


#: Basis names of :func:`feedforward_basis`.
BASES = ('velocity', 'acceleration', 'coulomb', 'jerk', 'snap', 'ripple_sin', 'ripple_cos')

#: The force-ripple bases: sin / cos of 2 pi r / ripple_period, dividing the others.
RIPPLE_BASES = ('ripple_sin', 'ripple_cos')

#: Smallest ``1 + c . w`` of the ripple modulation (guards the division).
RIPPLE_FLOOR = 0.5

#: Default period of the ripple bases [m].
RIPPLE_PERIOD = 0.02


#: The paper's basis (eq. 12).
DEFAULT_BASES = ('velocity', 'acceleration')


#: Default smoothing velocity of the ``coulomb`` basis [m/s].
COULOMB_VELOCITY = 5e-3


def feedforward_basis(r, sample_time, bases=DEFAULT_BASES,
                      coulomb_velocity=COULOMB_VELOCITY, ripple_period=RIPPLE_PERIOD):
    """
    Basis signals ``Psi(r)`` of the feedforward operator, one row per basis.

    Every row is the zero-order-hold (ZOH) input that a chain of integrators
    needs to follow r, centred on the hold interval ``[t_k, t_k+1]`` (the
    half-sample preview of the module docstring). For ``1/s^n`` the exact
    inverse of the ZOH chain, in ``D = d/dt`` at ``t_k + Ts/2``, is
    ``D^n - (Ts^2 / 24) D^(n+2) + O(Ts^4 D^(n+4))`` (n >= 2); the stencils
    match it to that order:

    - ``velocity``: ``(r_k+1 - r_k) / Ts`` (exact for the ZOH integrator);
    - ``acceleration``: ``(-1, 7, -6, -6, 7, -1) / (8 Ts^2)`` on ``r_k+3 .. r_k-2``;
    - ``jerk``: ``(-1, 11, -28, 28, -11, 1) / (6 Ts^3)`` on ``r_k+3 .. r_k-2``;
    - ``snap``: ``(-1, 8, -18, 11, 11, -18, 8, -1) / (6 Ts^4)`` on ``r_k+4 .. r_k-3``;
    - ``coulomb``: ``tanh(v_k / coulomb_velocity)``, the smoothed sign of the
      velocity row (dimensionless, so its theta is a current [A]);
    - ``ripple_sin``, ``ripple_cos``: ``w = sin`` / ``cos(2 pi rbar_k /
      ripple_period)``, ``rbar_k = (r_k + r_k+1) / 2`` the position at the
      middle of the hold interval. They do not add: their gains c divide the
      other rows, ``x = (sum theta_i Psi_i) / (1 + c . w)``
      (:func:`feedforward_operator`), the exact inverse of a motor constant
      ``Kf (1 + a sin(2 pi p / P + phase))``.

    Parameters
    ----------
    r : numpy.ndarray
        Reference [m], shape ``(N,)``.
    sample_time : float
        Ts [s].
    bases : sequence of str
        Names from :data:`BASES`, each at most once, in the order of the rows
        (and of theta). The default is the paper's ``[velocity, acceleration]``.
    coulomb_velocity : float
        Smoothing velocity v_s [m/s] of the ``coulomb`` row, > 0.
    ripple_period : float
        Period of the ripple rows [m], > 0.

    Returns
    -------
    numpy.ndarray
        Shape ``(len(bases), N)``: velocity [m/s], acceleration [m/s^2], jerk
        [m/s^3], snap [m/s^4], coulomb [-], ripple rows [-].

    """
    r = np.asarray(r, dtype=float)
    if r.ndim != 1 or r.size < 2:
        raise ValueError('the reference must be 1-D with at least 2 samples')
    bases = validate_bases(bases)
    if 'coulomb' in bases and not (math.isfinite(coulomb_velocity) and coulomb_velocity > 0.0):
        raise ValueError(f'coulomb_velocity = {coulomb_velocity!r} must be finite and > 0')
    ripple = any(b in RIPPLE_BASES for b in bases)
    if ripple and not (math.isfinite(ripple_period) and ripple_period > 0.0):
        raise ValueError(f'ripple_period = {ripple_period!r} must be finite and > 0')
    n = r.size
    ext = np.concatenate([np.full(3, r[0]), r, np.full(4, r[-1])])  # ext[i+3] = r_i
    basis = np.empty((len(bases), n))
    for row, name in enumerate(bases):
        if name in ('velocity', 'coulomb'):
            vel = (ext[4:n + 4] - ext[3:n + 3]) / sample_time
            basis[row] = vel if name == 'velocity' else np.tanh(vel / coulomb_velocity)
        elif name in RIPPLE_BASES:
            angle = np.pi * (ext[3:n + 3] + ext[4:n + 4]) / ripple_period  # 2 pi rbar / P
            basis[row] = np.sin(angle) if name == 'ripple_sin' else np.cos(angle)
        else:
            basis[row] = _stencil(ext, n, name, sample_time)
    return basis


def _stencil(ext, n, name, sample_time):
    """Apply the finite-difference stencil of ``name`` to the extended reference."""
    taps, lead, order = _STENCILS[name]
    acc = np.zeros(n)
    for j, tap in enumerate(taps):  # tap j multiplies r_(k + lead - j)
        acc += tap * ext[3 + lead - j:3 + lead - j + n]
    return acc / sample_time ** order


def validate_bases(bases):
    """
    Check a basis selection; return it as a tuple of names.

    Parameters
    ----------
    bases : sequence of str
        Names from :data:`BASES`.

    Returns
    -------
    tuple of str

    Raises
    ------
    ValueError
        Empty, unknown or repeated names.

    """
    if isinstance(bases, str):
        raise ValueError(f'feedforward.bases = {bases!r} must be a list of names')
    bases = tuple(bases)
    if not bases:
        raise ValueError('feedforward.bases must not be empty')
    for name in bases:
        if name not in BASES:
            raise ValueError(f'feedforward.bases entry {name!r} must be one of '
                             f'{", ".join(BASES)}')
    if len(set(bases)) != len(bases):
        raise ValueError(f'feedforward.bases = {list(bases)} repeats a name')
    return bases


def feedforward_operator(theta, basis, bases=None):
    """
    ``F(theta) r = theta1 v + theta2 a`` (eq. 12), or ``Psi(r) theta`` for any basis [A].

    With ripple rows (``bases`` naming them) the result is
    ``(sum of the other rows' theta_i Psi_i) / (1 + c . w)``, c the ripple rows'
    gains and w their rows (:func:`operator_jacobian` has the derivatives).

    Parameters
    ----------
    theta : array_like
        One gain per basis row, e.g. ``[theta1, theta2]``: velocity [A s/m] and
        acceleration [A s^2/m] gains.
    basis : numpy.ndarray
        ``feedforward_basis(r, Ts, bases)``, shape ``(len(theta), N)``.
    bases : sequence of str, optional
        The rows' names; needed only when some are ripple rows.

    Returns
    -------
    numpy.ndarray
        Shape ``(N,)``.

    """
    if bases is not None and any(b in RIPPLE_BASES for b in bases):
        return operator_jacobian(theta, basis, bases)[0]
    theta = np.asarray(theta, dtype=float)
    if theta.shape != (len(basis),):
        raise ValueError(f'theta has {theta.size} values, the basis {len(basis)} rows')
    out = theta[0] * basis[0] + theta[1] * basis[1] if theta.size >= 2 else theta[0] * basis[0]
    for i in range(2, theta.size):
        out = out + theta[i] * basis[i]
    return out


def operator_jacobian(theta, basis, bases):
    """
    Return the feedforward operator and its derivatives with respect to theta.

    Parameters
    ----------
    theta : array_like
        One gain per row.
    basis : numpy.ndarray
        ``feedforward_basis(r, Ts, bases)``, shape ``(len(theta), N)``.
    bases : sequence of str
        The rows' names.

    Returns
    -------
    x : numpy.ndarray
        ``(sum_i theta_i Psi_i) / (1 + c . w)`` over the non-ripple rows i and
        the ripple rows (gains c, rows w), shape ``(N,)``; ``1 + c . w`` is
        kept >= :data:`RIPPLE_FLOOR`.
    jacobian : numpy.ndarray
        ``dx / dtheta``, shape ``(len(theta), N)``: ``Psi_i / (1 + c . w)``
        for a non-ripple row, ``-x w_j / (1 + c . w)`` for a ripple row.

    """
    theta = np.asarray(theta, dtype=float)
    if theta.shape != (len(basis),) or len(bases) != len(basis):
        raise ValueError(f'theta has {theta.size} values, the basis {len(basis)} rows')
    ripple = np.array([b in RIPPLE_BASES for b in bases])
    num = theta[~ripple] @ basis[~ripple]
    den = np.maximum(1.0 + theta[ripple] @ basis[ripple], RIPPLE_FLOOR) if ripple.any() \
        else np.ones_like(num)
    x = num / den
    jac = np.empty_like(basis)
    jac[~ripple] = basis[~ripple] / den
    jac[ripple] = -basis[ripple] * (x / den)
    return x, jac
