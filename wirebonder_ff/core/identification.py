"""
Identification of the nominal model from excitation trials (what the learner sees).

Three steps, each usable alone, so that a node and ``reproduce`` run the trials
between them:

1. :func:`~wirebonder_ff.core.excitation.design_excitation` plans one trial: a
   periodic multisine feedforward f [A] on a slow constant-velocity reference
   r [m] (module :mod:`wirebonder_ff.core.excitation`).
2. :func:`~wirebonder_ff.core.frf.estimate_frf` takes the records of such trials
   (rows r, y, e, f, u; never the plant's parameters or its noise-free state)
   and estimates the plant FRF ``P = Y / U`` from the command u to the encoder y
   at the excited lines, with its variance per line from the spread over the
   periods (module :mod:`wirebonder_ff.core.frf`).
3. :func:`fit_nominal_model` (this module) fits ``m/Kf``, ``d/Kf``, up to a
   few flexible modes, a first-order current-loop lag and an input delay of the
   plant's form (:class:`~wirebonder_ff.core.nominal.NominalModel`) to that
   FRF, weighted by its inverse standard deviation.

:func:`identify` runs 2 and 3 and times them. Every refusal raises
:class:`~wirebonder_ff.core.frf.IdentificationError` with the reason.
"""

from dataclasses import dataclass, field, replace
import math
import time

import numpy as np
from scipy.ndimage import median_filter
from scipy.optimize import least_squares
from scipy.signal import cont2discrete

from .frf import estimate_frf, IdentificationError
from .nominal import _continuous, discrete_frequency_response, NominalModel

__all__ = ['IdentificationResult', 'fit_nominal_model', 'fit_rigid_and_modes', 'identify']


@dataclass
class IdentificationResult:
    """
    The identified nominal model and the data it was fitted to.

    Attributes
    ----------
    mass_over_kf : float
        m/Kf [A s^2/m].
    damping_over_kf : float
        d/Kf [A s/m].
    flex_modes : list of tuple
        ``[(frequency_hz, zeta), ...]``, ascending in frequency.
    fit_error : float
        Relative rms misfit ``sqrt(mean(|P_model - P|^2 / |P|^2))`` over the
        lines with an SNR of 10 or more (where the noise alone adds < 10 %) [-].
    frequencies : numpy.ndarray
        Line frequencies [Hz].
    frf, frf_std : numpy.ndarray
        Measured FRF [m/A] (complex) and its standard deviation.
    model_frf : numpy.ndarray
        FRF of the fitted model at the lines [m/A].
    motor_constant : float
        The configured Kf [N/A] the physical parameters are scaled with.
    sample_time : float
        Ts [s].
    chi2 : float
        Weighted misfit per real residual (1 = at the noise level).
    order_costs : list of float
        Weighted cost of the best fit with 0, 1, ... modes (model-order choice).
    seconds : float
        Time of the estimate and fit [s].
    parameter_std : dict
        Standard deviations from the Jacobian (``mass_over_kf``, ...).
    delay_samples : int
        Input delay of the model [samples].
    current_loop_hz : float
        Bandwidth of the fitted first-order current loop [Hz]; 0: none (the
        lag did not lower the misfit enough to be kept).
    cost : float
        Weighted least-squares cost of the fit (sum of squared weighted
        residuals) [-].
    force_ripple : wirebonder_ff.core.force_ripple.RippleEstimate or None
        The force ripple read off the excitation records
        (:func:`~wirebonder_ff.core.force_ripple.estimate_force_ripple`); None
        when not estimated (an FRF-only identification).

    """

    mass_over_kf: float
    damping_over_kf: float
    flex_modes: list
    fit_error: float
    frequencies: np.ndarray
    frf: np.ndarray
    frf_std: np.ndarray
    model_frf: np.ndarray
    motor_constant: float
    sample_time: float
    chi2: float = math.nan
    order_costs: list = field(default_factory=list)
    seconds: float = 0.0
    parameter_std: dict = field(default_factory=dict)
    delay_samples: int = 0
    current_loop_hz: float = 0.0
    cost: float = math.nan
    force_ripple: object = None

    @property
    def mass(self):
        """``Kf * (m/Kf)`` with the configured Kf [kg]."""
        return self.motor_constant * self.mass_over_kf

    @property
    def damping(self):
        """``Kf * (d/Kf)`` [N s/m]."""
        return self.motor_constant * self.damping_over_kf

    def nominal_model(self):
        """Return the identified model as a :class:`NominalModel`."""
        return NominalModel(mass=self.mass, motor_constant=self.motor_constant,
                            damping=self.damping,
                            flex_frequency_hz=tuple(f for f, _ in self.flex_modes),
                            flex_damping=tuple(z for _, z in self.flex_modes),
                            delay_samples=int(self.delay_samples),
                            servo_rate_hz=1.0 / self.sample_time,
                            current_loop_hz=float(self.current_loop_hz))

    def as_parameters(self):
        """
        Return the identified model as ``ilc_learner`` parameter values.

        Returns
        -------
        dict
            ``model.mass`` [kg], ``model.damping`` [N s/m] (with the configured
            Kf), ``model.flex_frequency_hz`` [Hz] and ``model.flex_damping`` [-]
            (lists, possibly empty), ``model.delay_samples``,
            ``model.current_loop_hz`` [Hz].

        """
        return {'model.mass': float(self.mass), 'model.damping': float(self.damping),
                'model.flex_frequency_hz': [float(f) for f, _ in self.flex_modes],
                'model.flex_damping': [float(z) for _, z in self.flex_modes],
                'model.delay_samples': int(self.delay_samples),
                'model.current_loop_hz': float(self.current_loop_hz)}

    def as_dict(self):
        """Return the results.json entry ``identification``."""
        return {'mass_over_kf': float(self.mass_over_kf),
                'damping_over_kf': float(self.damping_over_kf),
                'flex_modes': [{'frequency_hz': float(f), 'damping': float(z)}
                               for f, z in self.flex_modes],
                'current_loop_hz': float(self.current_loop_hz),
                'fit_error': float(self.fit_error), 'seconds': float(self.seconds),
                'force_ripple': None if self.force_ripple is None
                else self.force_ripple.as_dict()}


def _first_mode(lag):
    """Index of the first mode's parameter in theta (after the rigid body and the lag)."""
    return 3 if lag else 2


def _model_frf(theta, n_modes, freqs, ts, lag=False):
    """
    ZOH FRF of the parametrised model.

    ``theta = [log a2, a1 / a2, (log wc if lag), (log wn, log z) per mode]``.
    """
    a2 = math.exp(theta[0])
    a1 = theta[1] * a2
    k = _first_mode(lag)
    wc = math.exp(theta[2]) if lag else 0.0
    wns = [math.exp(theta[k + 2 * i]) for i in range(n_modes)]
    zetas = [math.exp(theta[k + 1 + 2 * i]) for i in range(n_modes)]
    ad, bd, cd, dd, _ = cont2discrete(_continuous(a2, a1, wns, zetas, wc), ts, method='zoh')
    return discrete_frequency_response((ad, bd, cd, dd), freqs, ts)


def _fit(theta0, n_modes, freqs, g, weight, ts, bounds, lag=False):
    def residual(theta):
        r = (_model_frf(theta, n_modes, freqs, ts, lag) - g) * weight
        return np.concatenate([r.real, r.imag])
    sol = least_squares(residual, theta0, bounds=bounds, x_scale='jac', method='trf',
                        max_nfev=40 * (len(theta0) + 1))
    return sol


def _smoothed_std(est, width=9):
    """Std for the weights: relative variance median-filtered over neighbouring lines."""
    g_abs = np.abs(est.frf)
    rel = (est.frf_std / np.maximum(g_abs, 1e-300)) ** 2
    rel = median_filter(rel, size=min(width, rel.size), mode='nearest')
    return g_abs * np.sqrt(np.maximum(rel, 1e-30))


def fit_nominal_model(est, motor_constant, max_delay=3, current_loop=True, min_delay=0,
                      **options):
    """
    Fit the model with an integer input delay of ``min_delay`` .. ``max_delay`` samples.

    For every candidate delay ``nd`` the measured FRF is advanced by it
    (``P e^{j w Ts nd}``) and :func:`fit_rigid_and_modes` fits the rest, without
    and (``current_loop``) with a first-order current-loop lag; the lag is kept
    when it lowers the weighted cost by more than ``order_gain`` (0.2) of it and
    by more than 20, as a mode is. The fit with the smallest weighted misfit
    (``chi2``) among those not refused wins. A computational or drive delay is a
    pure phase lag ``w Ts nd`` that neither the rigid body nor a flexible mode
    can mimic; a current loop of bandwidth ``fc`` lags by ``atan(f / fc)`` and
    lowers the gain by ``1 / sqrt(1 + (f / fc)^2)``, which a delay does not.

    Parameters
    ----------
    est : wirebonder_ff.core.frf.FrfEstimate
        The measured FRF.
    motor_constant : float
        Configured Kf [N/A].
    max_delay : int
        Largest delay tried [samples], >= 0.
    min_delay : int
        Smallest delay tried [samples] (the loop delay d: the FRF from the
        command to y cannot have less).
    current_loop : bool
        Also try the model with a current-loop lag.
    **options
        Passed to :func:`fit_rigid_and_modes`.

    Returns
    -------
    IdentificationResult
        With ``delay_samples``; ``frf`` is the measurement as given and
        ``model_frf`` includes the delay.

    Raises
    ------
    wirebonder_ff.core.frf.IdentificationError
        When every candidate delay is refused (the zero-delay reason).

    """
    best, first_error = None, None
    lag = np.exp(-2j * np.pi * np.asarray(est.frequencies, dtype=float) * est.sample_time)
    gain = options.get('order_gain', 0.2)
    for nd in range(int(min_delay), int(max_delay) + 1):
        shifted = replace(est, frf=np.asarray(est.frf) / lag ** nd)
        fits = []
        for with_lag in (False, True) if current_loop else (False,):
            try:
                fits.append(fit_rigid_and_modes(shifted, motor_constant,
                                                current_loop=with_lag, **options))
            except IdentificationError as err:
                # Report the zero-delay reason, unless it is only the symptom of a
                # wrong delay (a low-frequency phase that is not a mass's).
                if first_error is None or 'not that of a mass' in str(first_error):
                    first_error = err
        if not fits:
            continue
        res = fits[0]
        if len(fits) == 2 and fits[0].cost - fits[1].cost > max(gain * fits[0].cost, 20.0):
            res = fits[1]   # the lag pays for itself (one refused: the other is fits[0])
        if best is None or res.chi2 < best.chi2:
            res.delay_samples = nd
            best = res
    if best is None:
        raise first_error
    best.frf = np.asarray(est.frf)
    best.model_frf = best.model_frf * lag ** best.delay_samples
    return best


def fit_rigid_and_modes(est, motor_constant, max_modes=3, min_snr=10.0, max_fit_error=0.1,
                        order_gain=0.2, edge_fraction=0.03, min_zeta=1e-3, max_zeta=0.5,
                        current_loop=False):
    """
    Fit m/Kf, d/Kf, up to ``max_modes`` flexible modes (and a current loop) to a FRF.

    The model is the ZOH discretisation of the plant's form (see
    :class:`~wirebonder_ff.core.nominal.NominalModel`), so the half-sample hold
    and the high-frequency distortion of the discretisation are not mistaken for
    parameters. Residuals ``(P_model - P) / std`` (real and imaginary parts),
    ``std`` median-smoothed over 9 neighbouring lines (4 periods give a variance
    with 3 degrees of freedom per line, too rough to weight with alone);
    :func:`scipy.optimize.least_squares` (trf) on log-parameters.

    Initial guess and model order: the rigid body from the lowest fifth of the
    band (``1/P ~ -a2 w^2 + j a1 w``), refined over the whole band; then,
    repeatedly, a mode at the peak of ``|P / P_model|`` (the deviation of
    ``|P s^2|`` from the current fit), zeta from the peak height
    ``1 / (2 zeta)``, and a refit of all parameters. A mode is kept only when
    it lowers the weighted cost by more than ``order_gain`` of it and by more
    than 20 (ten times what two free parameters remove from pure noise).

    With ``current_loop`` the model has a first-order current-loop lag
    ``wc / (s + wc)`` in front of the rigid body: after the rigid fit ``wc``
    starts from the residual ``P_rigid / P ~ 1 + j w / wc`` over the upper half
    of the band (bounded to 0.1 .. 100 x the band's top), and is refined with
    the rigid body before the modes are added.

    Parameters
    ----------
    est : wirebonder_ff.core.frf.FrfEstimate
        The measured FRF.
    motor_constant : float
        Configured Kf [N/A] (not identifiable from current to position).
    max_modes : int
        Most flexible modes tried.
    min_snr : float
        Refuse when the median SNR ``|P| / std`` of the lines is below it.
    max_fit_error : float
        Refuse when the relative rms misfit exceeds it.
    order_gain : float
        Relative cost reduction a further mode must bring.
    edge_fraction : float
        Refuse a mode within this fraction of the band's width of its edges.
    min_zeta, max_zeta : float
        Bounds of the mode damping.
    current_loop : bool
        Fit a first-order current-loop lag too.

    Returns
    -------
    IdentificationResult
        The fit (``seconds`` is 0; :func:`identify` fills it in).

    Raises
    ------
    wirebonder_ff.core.frf.IdentificationError
        Non-finite data, SNR too low, misfit too large, a mode at the band edge.

    """
    freqs, g = _checked_frf(est, motor_constant, min_snr)
    ts = est.sample_time
    weight = 1.0 / _smoothed_std(est)
    theta, lo_b, hi_b = _rigid_start(freqs, g, ts)
    band = (freqs[0], freqs[-1])
    wn_bounds = (2.0 * np.pi * 0.5 * band[0], 2.0 * np.pi * 0.5 / ts * 0.999)
    sol = _fit(theta, 0, freqs, g, weight, ts, (lo_b, hi_b))
    if current_loop:
        sol, lo_b, hi_b = _lag_start(sol, est, weight, (lo_b, hi_b))
    (sol, n), costs = _add_modes(est, sol, weight, (lo_b, hi_b), wn_bounds, max_modes,
                                 order_gain, (min_zeta, max_zeta), current_loop)
    theta = sol.x
    model = _model_frf(theta, n, freqs, ts, current_loop)
    good = est.snr >= 10.0
    fit_error = float(np.sqrt(np.mean(np.abs(model[good] - g[good]) ** 2
                                      / np.abs(g[good]) ** 2)))
    k = _first_mode(current_loop)
    modes = sorted((math.exp(theta[k + 2 * i]) / (2.0 * np.pi), math.exp(theta[k + 1 + 2 * i]))
                   for i in range(n))
    _check_fit(modes, band, edge_fraction, fit_error, max_fit_error)
    a2 = math.exp(theta[0])
    dof = max(2 * freqs.size - theta.size, 1)
    chi2 = 2.0 * sol.cost / dof
    return IdentificationResult(
        mass_over_kf=a2, damping_over_kf=float(theta[1] * a2), flex_modes=modes,
        fit_error=fit_error, frequencies=freqs, frf=g, frf_std=np.asarray(est.frf_std),
        model_frf=model, motor_constant=float(motor_constant), sample_time=ts, chi2=chi2,
        order_costs=costs, parameter_std=_parameter_std(sol, modes, chi2, current_loop),
        current_loop_hz=math.exp(theta[2]) / (2.0 * np.pi) if current_loop else 0.0,
        cost=2.0 * sol.cost)


def _checked_frf(est, motor_constant, min_snr):
    """Validate the fit's inputs; return the line frequencies [Hz] and the FRF [m/A]."""
    if not (math.isfinite(motor_constant) and motor_constant > 0.0):
        raise ValueError(f'motor_constant = {motor_constant!r} must be finite and > 0')
    freqs = np.asarray(est.frequencies, dtype=float)
    g = np.asarray(est.frf, dtype=complex)
    if not (np.all(np.isfinite(g)) and np.all(np.isfinite(est.frf_std))):
        raise IdentificationError('the FRF estimate has non-finite values')
    if freqs.size < 8:
        raise IdentificationError(f'{freqs.size} lines: too few for a fit')
    snr = np.median(est.snr)
    if not snr >= min_snr:
        raise IdentificationError(f'median SNR of the FRF {snr:.3g} < {min_snr:g}: raise the '
                                  'excitation amplitude or the number of periods')
    return freqs, g


def _rigid_start(freqs, g, ts):
    """Rigid-body initial guess from the lowest fifth of the band, with its bounds."""
    w = 2.0 * np.pi * freqs
    low = freqs <= freqs[0] + 0.2 * (freqs[-1] - freqs[0])
    inv = 1.0 / g[low]
    a2 = float(np.median(-inv.real / w[low] ** 2))
    a1 = float(np.median(inv.imag / w[low]))
    if not a2 > 0.0:
        raise IdentificationError('the low-frequency FRF is not that of a mass (negative '
                                  'or zero m/Kf): check the sign of the encoder and drive')
    lo_b = [math.log(a2) - 5.0, 0.0]     # m/Kf within a factor e^5 of the first guess
    hi_b = [math.log(a2) + 5.0, 1e3 / ts]
    theta = np.array([math.log(a2), min(max(a1 / a2, 0.0), 1e2 / ts)])
    return theta, lo_b, hi_b


def _lag_start(sol, est, weight, rigid_bounds):
    """
    Add the current-loop lag to a rigid fit and refit; return ``(sol, lo_b, hi_b)``.

    ``wc`` starts from ``P_rigid / P ~ 1 + j w / wc`` (median over the upper half
    of the band where the SNR is 10 or more and the phase lags), else at twice the
    band's top.
    """
    freqs = np.asarray(est.frequencies, dtype=float)
    g = np.asarray(est.frf, dtype=complex)
    ts = est.sample_time
    w = 2.0 * np.pi * freqs
    ratio = _model_frf(sol.x, 0, freqs, ts) / g
    upper = (freqs >= 0.5 * freqs[-1]) & (est.snr >= 10.0) & (ratio.imag > 0.0)
    w_top = w[-1]
    wc0 = float(np.median(w[upper] / ratio.imag[upper])) if np.any(upper) else 2.0 * w_top
    lo_b = list(rigid_bounds[0][:2]) + [math.log(0.1 * w_top)]
    hi_b = list(rigid_bounds[1][:2]) + [math.log(100.0 * w_top)]
    theta = np.concatenate([sol.x[:2], [math.log(wc0)]])
    theta = np.clip(theta, np.array(lo_b) + 1e-9, np.array(hi_b) - 1e-9)
    return _fit(theta, 0, freqs, g, weight, ts, (lo_b, hi_b), lag=True), lo_b, hi_b


def _add_modes(est, sol, weight, rigid_bounds, wn_bounds, max_modes, order_gain, zeta_bounds,
               lag=False):
    """
    Add flexible modes one at a time while each lowers the cost enough.

    Returns ``((sol, n_modes), costs)``: the best fit, its number of modes and
    the weighted cost of the fit with 0, 1, ... modes.
    """
    freqs = np.asarray(est.frequencies, dtype=float)
    g = np.asarray(est.frf, dtype=complex)
    ts = est.sample_time
    w = 2.0 * np.pi * freqs
    lo_b, hi_b = rigid_bounds
    wn_lo, wn_hi = wn_bounds
    min_zeta, max_zeta = zeta_bounds
    best = (sol, 0)
    costs = [2.0 * sol.cost]
    k = _first_mode(lag)
    for n in range(1, int(max_modes) + 1):
        prev_sol, prev_n = best
        if prev_n != n - 1:
            break
        model = _model_frf(prev_sol.x, prev_n, freqs, ts, lag)
        dev = np.abs(g / model)
        # Peak of the deviation where the data are good (SNR >= 3).
        dev = np.where(est.snr >= 3.0, dev, 0.0)
        known = [math.exp(prev_sol.x[k + 2 * i]) / (2 * np.pi) for i in range(prev_n)]
        for fk in known:  # not the same mode twice
            dev = np.where(np.abs(freqs - fk) < 0.05 * fk, 0.0, dev)
        # Only where the misfit is significant (running mean of the squared
        # weighted residual over 5 lines above 9, i.e. 3 std).
        z2 = np.convolve(np.abs((g - model) * weight) ** 2, np.ones(5) / 5.0, mode='same')
        dev = np.where(z2 > 9.0, dev, 0.0)
        i_pk = int(np.argmax(dev))
        if dev[i_pk] <= 1.0:
            break
        z0 = float(np.clip(1.0 / (2.0 * dev[i_pk]), 2 * min_zeta, 0.5 * max_zeta))
        theta = np.concatenate([prev_sol.x, [math.log(w[i_pk]), math.log(z0)]])
        bounds = (lo_b + [math.log(wn_lo), math.log(min_zeta)] * n,
                  hi_b + [math.log(wn_hi), math.log(max_zeta)] * n)
        theta = np.clip(theta, np.array(bounds[0]) + 1e-9, np.array(bounds[1]) - 1e-9)
        sol = _fit(theta, n, freqs, g, weight, ts, bounds, lag)
        cost = 2.0 * sol.cost
        costs.append(cost)
        if costs[-2] - cost > max(order_gain * costs[-2], 20.0):
            best = (sol, n)
    return best, costs


def _check_fit(modes, band, edge_fraction, fit_error, max_fit_error):
    """Refuse a mode at the band's edge or a misfit above ``max_fit_error``."""
    width = band[1] - band[0]
    for fk, _ in modes:
        if fk < band[0] + edge_fraction * width or fk > band[1] - edge_fraction * width:
            raise IdentificationError(
                f'a flexible mode at {fk:.4g} Hz lies at the edge of the excited band '
                f'{band[0]:.4g}-{band[1]:.4g} Hz: widen the band')
    if not fit_error <= max_fit_error:
        raise IdentificationError(
            f'the model does not fit the FRF: relative rms misfit {fit_error:.3g} > '
            f'{max_fit_error:g} (a dynamic the model form lacks: delay, current loop, '
            'more modes?)')


def _parameter_std(sol, modes, chi2, lag=False):
    """Return the parameter standard deviations from the Jacobian (empty if singular)."""
    theta = sol.x
    a2 = math.exp(theta[0])
    pstd = {}
    try:
        jac = sol.jac
        cov = np.linalg.inv(jac.T @ jac) * max(chi2, 1.0)
        sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
        pstd['mass_over_kf'] = float(a2 * sd[0])
        pstd['damping_over_kf'] = float(math.hypot(a2 * sd[1], theta[1] * a2 * sd[0]))
        k = _first_mode(lag)
        if lag:
            pstd['current_loop_hz'] = float(math.exp(theta[2]) / (2.0 * np.pi) * sd[2])
        for i, (fk, zk) in enumerate(modes):
            pstd[f'mode{i}_frequency_hz'] = float(fk * sd[k + 2 * i])
    except np.linalg.LinAlgError:
        pass
    return pstd


def identify(design, records, motor_constant, **fit_options):
    """
    FRF estimate and model fit from excitation records, timed.

    Parameters
    ----------
    design : wirebonder_ff.core.excitation.ExcitationDesign
        The plan the trials ran.
    records : TrialRecord or sequence of TrialRecord
        Their records.
    motor_constant : float
        Configured Kf [N/A].
    **fit_options
        Passed to :func:`fit_nominal_model`.

    Returns
    -------
    IdentificationResult
        With ``seconds`` the wall time of estimate and fit [s].

    Raises
    ------
    wirebonder_ff.core.frf.IdentificationError
        When the data do not support a fit (see :func:`~wirebonder_ff.core.frf.estimate_frf`,
        :func:`fit_nominal_model`).

    """
    t0 = time.perf_counter()
    est = estimate_frf(design, records)
    result = fit_nominal_model(est, motor_constant, **fit_options)
    result.seconds = time.perf_counter() - t0
    return result
