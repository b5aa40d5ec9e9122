"""
Closed-loop FRF estimate of the plant from the records of excitation trials.

:func:`estimate_frf` takes the records of trials planned by
:func:`~wirebonder_ff.core.excitation.design_excitation` (rows r, y, e, f, u;
never the plant's parameters or its noise-free state) and estimates the plant
FRF ``P = Y / U`` from the command u to the encoder y at the excited lines,
with its variance per line from the spread over the periods and the odd
distortion measured at the left-out lines (an :class:`FrfEstimate`). Every
refusal of the identification raises :class:`IdentificationError`.

Closed-loop estimate
--------------------
``P = Y / U`` with ``Y`` the DFT of ``y - r = -e`` and ``U`` the DFT of the
*measured* command u, both averaged over the periods before the ratio: the
feedforward f, periodic and independent of the noise, is the instrument, so
``Y / U = (Y / F) / (U / F)`` is consistent (the noise that the feedback feeds
from y back into u averages out; a ratio per period would be biased). The
measured input is used rather than the controller model ``u = C e + f``: the
current the plant reported applying (the ``u_applied`` row; the command u where
a record has none), which includes the actuator clip and the commands that came
too late on the wall clock (the plant held the previous one), and does not
rely on the controller running exactly the Tustin PID of the configuration.
"""

from dataclasses import dataclass

import numpy as np

__all__ = ['IdentificationError', 'FrfEstimate', 'estimate_frf', 'MAX_LOST_FRACTION']


class IdentificationError(ValueError):
    """The data do not support an identification (the message says why)."""


@dataclass
class FrfEstimate:
    """
    Plant FRF at the excited lines, from u to y, with its uncertainty.

    Attributes
    ----------
    frequencies : numpy.ndarray
        Line frequencies [Hz].
    frf : numpy.ndarray
        Complex estimate of ``P(e^{j w Ts})`` [m/A].
    frf_std : numpy.ndarray
        Standard deviation of ``frf`` [m/A] (complex circular: the std of the
        complex error, from the spread over the periods).
    periods : int
        Periods averaged.
    sample_time : float
        Ts [s].
    u_peak : float
        Largest |u| in the analysed periods [A].
    distortion_std : numpy.ndarray
        The part of ``frf_std`` due to the nonlinear distortion measured at the
        detection lines [m/A] (zeros without detection lines).

    """

    frequencies: np.ndarray
    frf: np.ndarray
    frf_std: np.ndarray
    periods: int
    sample_time: float
    u_peak: float
    distortion_std: np.ndarray = None

    @property
    def snr(self):
        """``|frf| / frf_std`` per line [-]."""
        return np.abs(self.frf) / np.maximum(self.frf_std, 1e-300)


#: Largest fraction of lost encoder samples an excitation record may have (bridged).
MAX_LOST_FRACTION = 0.01


def _signals(record):
    """
    Return the rows r, y, e, f, u of an excitation record, u the applied input.

    With a ``u_applied`` row (the current the plant reported applying) that row
    is the input: a command that came late (realtime) changes what the plant
    got, and the plant FRF is from what it got. Lost encoder samples
    (``meta['lost_at']``, at most :data:`MAX_LOST_FRACTION`) are bridged by
    linear interpolation of e and y; rejected (non-finite) readings, aborted
    or clipped trials refuse.
    """
    sig = getattr(record, 'signals', record)
    sig = np.asarray(sig, dtype=float)
    if sig.ndim != 2 or sig.shape[0] not in (5, 6):
        raise IdentificationError(f'a record must have the rows r, y, e, f, u (and '
                                  f'u_applied); got shape {sig.shape}')
    meta = getattr(record, 'meta', {}) or {}
    if meta.get('aborted'):
        raise IdentificationError(f'excitation trial {meta.get("trial_id")} was aborted: '
                                  f'{meta.get("abort_reason", "")}')
    if meta.get('saturated', 0):
        raise IdentificationError(f'{meta["saturated"]} samples of the excitation trial were '
                                  'clipped at u_max: lower peak_fraction')
    if int(meta.get('rejected', 0)):
        raise IdentificationError(f'{meta["rejected"]} non-finite encoder readings in an '
                                  'excitation trial')
    lost = np.asarray(meta.get('lost_at') or [], dtype=int)
    if lost.size > MAX_LOST_FRACTION * sig.shape[1]:
        raise IdentificationError(f'{lost.size} of {sig.shape[1]} encoder samples of an '
                                  f'excitation trial were lost (more than '
                                  f'{100 * MAX_LOST_FRACTION:g} %): the periods are no longer '
                                  'comparable')
    out = sig[:5].copy()
    if sig.shape[0] == 6:
        out[4] = sig[5]
    if lost.size:
        k = np.arange(sig.shape[1])
        keep = np.ones(k.size, dtype=bool)
        keep[lost] = False
        for row in (1, 2):
            out[row, ~keep] = np.interp(k[~keep], k[keep], out[row, keep])
    return out


def estimate_frf(design, records, min_periods=3, max_u_fraction=0.3):
    """
    Estimate the plant FRF from the records of excitation trials.

    Parameters
    ----------
    design : wirebonder_ff.core.excitation.ExcitationDesign
        The plan the trials ran.
    records : TrialRecord or sequence of TrialRecord
        Records (or ``(5, N)`` arrays r, y, e, f, u) of one or more trials of
        the plan; the periods of all of them are averaged.
    min_periods : int
        Refuse with fewer analysed periods in total (>= 2).
    max_u_fraction : float
        Refuse when ``max |u|`` exceeds this fraction of ``i_max`` (the command
        left the near-linear range).

    Returns
    -------
    FrfEstimate
        ``P = mean(Y) / mean(U)`` per line with its standard deviation
        (first-order propagation of the sample covariance of Y and U over the
        periods, divided by the number of periods).

    Raises
    ------
    IdentificationError
        Too few periods, short, aborted or non-finite records, f not the planned
        one, or a command beyond the near-linear range.

    """
    if hasattr(records, 'signals') or (isinstance(records, np.ndarray) and records.ndim == 2):
        records = [records]
    np_, p0 = design.period_samples, design.transient_samples
    n_an = design.periods * np_
    bins = np.asarray(design.lines)
    det = np.asarray(design.detection_lines, dtype=int)
    ys, us, yd, ud = [], [], [], []
    u_peak = 0.0
    plan = None
    for rec in records:
        sig = _signals(rec)
        if sig.shape[1] < p0 + n_an:
            raise IdentificationError(f'an excitation record has {sig.shape[1]} samples, the '
                                      f'plan needs {p0 + n_an}')
        seg = sig[:, p0:p0 + n_an]
        if not np.all(np.isfinite(seg)):
            raise IdentificationError('an excitation record has non-finite samples')
        if plan is None:
            plan = np.tile(design.multisine(), design.periods)
        if np.max(np.abs(seg[3] - plan)) > 1e-6 * max(design.peak, 1e-12):
            raise IdentificationError('the feedforward of a record is not the planned '
                                      'multisine (another trial, or the plan changed)')
        u_peak = max(u_peak, float(np.max(np.abs(seg[4]))))
        y = -seg[2].reshape(design.periods, np_)   # y - r = -e: the excitation's response
        u = seg[4].reshape(design.periods, np_)
        y_f, u_f = np.fft.rfft(y, axis=1), np.fft.rfft(u, axis=1)
        ys.append(y_f[:, bins])
        us.append(u_f[:, bins])
        yd.append(y_f[:, det])
        ud.append(u_f[:, det])
    if not ys:
        raise IdentificationError('no excitation records')
    y_p = np.vstack(ys)
    u_p = np.vstack(us)
    p = y_p.shape[0]
    if p < max(int(min_periods), 2):
        raise IdentificationError(f'{p} analysed periods: at least {max(int(min_periods), 2)} '
                                  'are needed for a variance estimate')
    if u_peak > max_u_fraction * design.i_max:
        raise IdentificationError(
            f'the command reached {u_peak:.3g} A, beyond {max_u_fraction:g} x i_max = '
            f'{max_u_fraction * design.i_max:.3g} A (outside the near-linear range of the '
            'saturation): lower peak_fraction or the velocity')
    y_m, u_m = y_p.mean(axis=0), u_p.mean(axis=0)
    if np.any(np.abs(u_m) == 0.0):
        raise IdentificationError('an excited line is absent from the command u')
    g = y_m / u_m
    dy, du = y_p - y_m, u_p - u_m
    var_y = np.sum(np.abs(dy) ** 2, axis=0) / (p - 1)
    var_u = np.sum(np.abs(du) ** 2, axis=0) / (p - 1)
    cov_yu = np.sum(dy * np.conj(du), axis=0) / (p - 1)
    rel = (var_y / np.abs(y_m) ** 2 + var_u / np.abs(u_m) ** 2
           - 2.0 * np.real(cov_yu / (y_m * np.conj(u_m))))
    var_g = np.abs(g) ** 2 * np.maximum(rel, 0.0) / p
    distortion = np.zeros(g.size)
    if det.size >= 2:
        distortion = _distortion_variance(design.frequencies, g, u_m, design.period_samples,
                                          design.sample_time, det,
                                          np.vstack(yd).mean(axis=0), np.vstack(ud).mean(axis=0))
        var_g = var_g + distortion
    return FrfEstimate(frequencies=design.frequencies, frf=g, frf_std=np.sqrt(var_g),
                       periods=p, sample_time=design.sample_time, u_peak=u_peak,
                       distortion_std=np.sqrt(distortion))


def _distortion_variance(freqs, g, u_m, np_, ts, det, y_det, u_det):
    """
    Variance of the FRF from the odd distortion seen at the unexcited odd lines.

    At a detection line the loop carries the distortion only: with G
    interpolated from the neighbouring excited lines, ``D = (Y - G U) / G`` is
    the distortion referred to the plant input (``x = u + d``), which the
    excited lines carry too; there it makes the error ``G D / U``. The input
    referred power varies slowly with frequency (the output-referred one falls
    like ``|P|^2``); it is taken as the mean over the three nearest detection
    lines.
    """
    f_det = det / (np_ * ts)
    g_det = np.interp(f_det, freqs, g.real) + 1j * np.interp(f_det, freqs, g.imag)
    power = np.abs((y_det - g_det * u_det) / g_det) ** 2
    near = np.argsort(np.abs(freqs[:, None] - f_det[None, :]), axis=1)[:, :3]
    return np.abs(g) ** 2 * np.mean(power[near], axis=1) / np.abs(u_m) ** 2
