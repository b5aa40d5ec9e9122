"""
Robust monotonic convergence of NOILC from a measured FRF, and its robustness filter.

With ``We = we I`` and ``Wf = wf I`` the NOILC update acts, away from the ends of
the trial, per frequency like

    f+ = (|SPh|^2 + wf')^-1 (|SPh|^2 f + SPh* e),     wf' = wf / we,

and with the true loop ``e = S r - SP f`` the trial-to-trial map of f is

    f+ - f* = L(w) (f - f*),   L = conj(SPh) (SPh - SP) / (|SPh|^2 + wf').

Its modulus ``rho(w) = |SPh| |SPh - SP| / (|SPh|^2 + wf')`` is the contraction
factor. A zero-phase filter Q applied to f after every update gives the
classical robust monotonic-convergence condition ``|Q(w)| rho(w) < 1`` for every
frequency (and every plant inside the uncertainty). The true SP is not known:
:func:`design_robustness_filter` takes the measured plant FRF ``P`` of
:mod:`.identification` and its standard deviation, so that with
``SP = P / (1 + P C)`` and ``|dSP| <= |S|^2 |dP|`` the worst case over the
uncertainty disk ``|P_true - P| <= k std`` is

    rho_wc = |SPh| (|SPh - SP| + |S|^2 k std) / (|SPh|^2 + wf').

Outside the measured band nothing is known: above it the relative uncertainty
of SP is taken as 100 % (``rho_wc = |SPh|^2 / (|SPh|^2 + wf')``), below it that
of the lowest lines. Q is a Butterworth low-pass run forwards and backwards
(``scipy.signal.sosfiltfilt``: zero phase, ``|Q| = |H|^2``), O(N); its cutoff is
the highest for which ``1 - max_w |Q| rho_wc >= margin``. The price of Q: the
error is not learned away above about the cutoff (the fixed point is biased
there), which is why it is chosen as high as the condition allows.
"""

from dataclasses import dataclass
import math

import numpy as np
from scipy.signal import butter, freqz, sosfiltfilt, sosfreqz

from .feedback import pid_transfer_function
from .sensitivity import ProcessSensitivity

__all__ = ['noilc_contraction', 'RobustnessFilter', 'design_robustness_filter']


def noilc_contraction(sp_model, sp_true, wf):
    """
    Per-frequency NOILC trial-to-trial factor ``conj(SPh) (SPh - SP) / (|SPh|^2 + wf)``.

    Parameters
    ----------
    sp_model, sp_true : numpy.ndarray
        Complex frequency responses of the model SP_hat and of the true SP [m/A].
    wf : float
        ``wf / we`` [m^2/A^2] (absolute, i.e. ``wf_relative * gain_scale^2``).

    Returns
    -------
    numpy.ndarray
        Complex factor; its modulus is the contraction factor rho.

    """
    sph = np.asarray(sp_model, dtype=complex)
    return np.conj(sph) * (sph - np.asarray(sp_true, dtype=complex)) / (np.abs(sph) ** 2 + wf)


@dataclass
class RobustnessFilter:
    """
    The robustness filter Q and the convergence margin it leaves.

    Attributes
    ----------
    cutoff_hz : float or None
        Butterworth cutoff [Hz]; None: no filter needed (Q = 1).
    order : int
        Butterworth order (the forward-backward run doubles it).
    sos : numpy.ndarray or None
        Second-order sections of the one-way filter.
    margin : float
        ``1 - max_w |Q| rho_wc``; > 0 means robust monotonic convergence.
    margin_without_filter : float
        ``1 - max_w rho_wc`` (plain NOILC).
    frequencies : numpy.ndarray
        Frequencies the condition was checked at [Hz].
    rho : numpy.ndarray
        Contraction factor with the measured FRF as the truth.
    rho_worst : numpy.ndarray
        Worst case over the uncertainty.
    q_gain : numpy.ndarray
        ``|Q|`` at those frequencies.
    wf_relative : float
        The NOILC weight it was designed for.
    required_wf_relative : float
        The smallest wf_relative that would give the margin without a filter.
    sample_time : float
        Ts [s].

    """

    cutoff_hz: object
    order: int
    sos: object
    margin: float
    margin_without_filter: float
    frequencies: np.ndarray
    rho: np.ndarray
    rho_worst: np.ndarray
    q_gain: np.ndarray
    wf_relative: float
    required_wf_relative: float
    sample_time: float

    def apply(self, f):
        """
        Filter a feedforward signal with Q (zero phase, O(N)).

        Parameters
        ----------
        f : numpy.ndarray
            Feedforward [A], shape ``(N,)``.

        Returns
        -------
        numpy.ndarray
            ``Q f`` [A] (a copy of f when no filter is needed).

        """
        f = np.asarray(f, dtype=float)
        if self.sos is None:
            return f.copy()
        return sosfiltfilt(self.sos, f)

    def as_dict(self):
        """Summary for the run_ilc reply and diagnostics."""
        return {'cutoff_hz': None if self.cutoff_hz is None else float(self.cutoff_hz),
                'order': int(self.order), 'margin': float(self.margin),
                'margin_without_filter': float(self.margin_without_filter),
                'wf_relative': float(self.wf_relative),
                'required_wf_relative': float(self.required_wf_relative)}


def _q_gain(cutoff_hz, order, freqs, fs):
    sos = butter(order, cutoff_hz, fs=fs, output='sos')
    _, h = sosfreqz(sos, worN=freqs, fs=fs)
    return sos, np.abs(h) ** 2


def design_robustness_filter(frf, model, gains, wf_relative, k_std=3.0, margin=0.1, order=4,
                             min_cutoff_hz=5.0, grid=400):
    """
    Choose Q (and report the wf needed without it) from a measured FRF.

    Parameters
    ----------
    frf : FrfEstimate or IdentificationResult
        Measured plant FRF: ``frequencies`` [Hz], ``frf`` [m/A], ``frf_std``.
    model : wirebonder_ff.core.nominal.NominalModel
        The learner's nominal model (SP_hat is built from it and the gains).
    gains : wirebonder_ff.core.feedback.PidGains
        Controller gains.
    wf_relative : float
        NOILC weight relative to ``gain_scale^2`` (``we`` = 1).
    k_std : float
        Width of the uncertainty disk in standard deviations.
    margin : float
        Required ``1 - max |Q| rho_wc``, in (0, 1).
    order : int
        Butterworth order.
    min_cutoff_hz : float
        Lowest cutoff tried [Hz].
    grid : int
        Points of the frequency grid outside the measured band.

    Returns
    -------
    RobustnessFilter
        The filter with the highest cutoff that meets the margin; if none does,
        the lowest tried, with its (insufficient) margin: the caller raises
        wf (``required_wf_relative``) or refuses.

    """
    if not (0.0 < margin < 1.0):
        raise ValueError(f'margin = {margin!r} must be in (0, 1)')
    if not (math.isfinite(wf_relative) and wf_relative > 0.0):
        raise ValueError(f'wf_relative = {wf_relative!r} must be finite and > 0')
    ts = model.sample_time
    fs = 1.0 / ts
    sp_hat_op = ProcessSensitivity.from_nominal(model, gains)
    wf = wf_relative * sp_hat_op.gain_scale ** 2
    b, a = pid_transfer_function(gains, ts)
    lines = np.asarray(frf.frequencies, dtype=float)
    g = np.asarray(frf.frf, dtype=complex)
    std = np.asarray(frf.frf_std, dtype=float)
    below = np.linspace(0.0, lines[0], max(grid // 20, 2), endpoint=False)[1:]
    above = np.linspace(lines[-1], 0.5 * fs, grid)[1:]
    freqs = np.concatenate([below, lines, above])

    def sp_of(p, f):
        _, c = freqz(b, a, worN=2.0 * np.pi * f * ts)
        return p / (1.0 + p * c), 1.0 / (1.0 + p * c)

    ph = model.frequency_response(freqs)
    sph, _ = sp_of(ph, freqs)
    sp_meas, s_meas = sp_of(g, lines)
    n_lo = below.size
    n_hi = n_lo + lines.size
    delta = np.empty(freqs.size)
    rho = np.full(freqs.size, np.nan)
    line_delta = np.abs(sph[n_lo:n_hi] - sp_meas) + np.abs(s_meas) ** 2 * k_std * std
    delta[n_lo:n_hi] = line_delta
    rel_low = float(np.max(line_delta[:3] / np.abs(sph[n_lo:n_lo + 3])))
    delta[:n_lo] = rel_low * np.abs(sph[:n_lo])
    delta[n_hi:] = np.abs(sph[n_hi:])
    den = np.abs(sph) ** 2 + wf
    rho_wc = np.abs(sph) * delta / den
    rho[n_lo:n_hi] = np.abs(noilc_contraction(sph[n_lo:n_hi], sp_meas, wf))
    required = float(max(np.max(np.abs(sph) * delta / (1.0 - margin) - np.abs(sph) ** 2), 0.0)
                     / sp_hat_op.gain_scale ** 2)
    plain = 1.0 - float(np.max(rho_wc))
    common = {'frequencies': freqs, 'rho': rho, 'rho_worst': rho_wc,
              'wf_relative': float(wf_relative), 'required_wf_relative': required,
              'sample_time': ts, 'order': int(order), 'margin_without_filter': plain}
    if plain >= margin:
        return RobustnessFilter(cutoff_hz=None, sos=None, margin=plain,
                                q_gain=np.ones(freqs.size), **common)
    chosen = None
    for cutoff in np.geomspace(0.45 * fs, min_cutoff_hz, 120):
        sos, q = _q_gain(cutoff, order, freqs, fs)
        m = 1.0 - float(np.max(q * rho_wc))
        chosen = (cutoff, sos, q, m)
        if m >= margin:
            break
    cutoff, sos, q, m = chosen
    return RobustnessFilter(cutoff_hz=float(cutoff), sos=sos, margin=m, q_gain=q, **common)
