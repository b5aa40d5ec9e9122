"""
Identification of the nominal model from excitation trials (what the learner sees).

Three steps, each usable alone, so that a node and ``reproduce`` run the trials
between them:

1. :func:`design_excitation` plans one trial: a periodic multisine feedforward
   f [A] on a slow constant-velocity reference r [m].
2. :func:`estimate_frf` takes the records of such trials (rows r, y, e, f, u;
   never the plant's parameters or its noise-free state) and estimates the plant
   FRF ``P = Y / U`` from the command u to the encoder y at the excited lines,
   with its variance per line from the spread over the periods.
3. :func:`fit_nominal_model` fits ``m/Kf``, ``d/Kf`` and up to a few flexible
   modes of the plant's form (:class:`~wirebonder_ff.core.nominal.NominalModel`)
   to that FRF, weighted by its inverse standard deviation.

:func:`identify` runs 2 and 3 and times them. Every refusal raises
:class:`IdentificationError` with the reason.

Why this excitation
-------------------
- *Periodic* (P periods after one transient period, an integer number of
  periods of the DFT length): no leakage, no window; the transient of the loop
  is discarded with the first period, and the spread of the P periods gives the
  noise variance per line without a noise model.
- *Multisine with Schroeder phases*: a flat (or shaped) line spectrum with a
  crest factor of about 1.7, so the command stays small in peak for a given
  power per line: the whole excitation remains in the near-linear range of the
  saturation. *Random-odd* lines by default (odd multiples of
  ``1 / (Np Ts)``, one of every four left out at random): even nonlinearities
  fall on the unexcited even lines, and an odd one such as ``tanh`` (or the
  remaining friction) puts its distortion on odd lines, where the left-out ones
  measure it: :func:`estimate_frf` adds it to the variance, which matters at
  low frequencies, where the loop gain makes U small (``U = S F``) and an
  input disturbance weighs ``|P C|`` times more. The grid (2 Hz at the
  defaults, 4 Hz at a left-out line) is dense enough for modes with damping
  0.01 (half-power width ``2 zeta fn`` = 6 Hz at 300 Hz).
- *Amplitude*: the multisine's peak is ``peak_fraction * min(i_max, u_max)``,
  0.1 by default. For ``g(u) = i_max tanh(u / i_max)`` the best linear
  approximation of a zero-mean input of rms sigma has the gain
  ``E[g'(u)] ~ 1 - sigma^2 / i_max^2``; with the crest factor ~1.7 a peak of
  0.1 i_max gives sigma ~ 0.06 i_max and a gain error of ~0.35 % (1.4 % at a peak
  of 0.2 i_max), which is the bias of m/Kf. ``i_max`` here is the configured
  value (a rough figure is enough: the error scales with its square).
- *Shaped spectrum*: the amplitude per line rises proportional to frequency up to
  ``knee_hz`` and is flat above: below the knee the plant's gain (1/w^2) gives a
  high SNR anyway, while a flat spectrum there would move the stage fast
  (the velocity of the response is dominated by the lowest lines).
- *On a slow constant-velocity move* (``velocity`` [m/s], reached with a smooth
  ramp inside the transient period): Coulomb friction ``Fc sign(v)`` is then a
  constant force that the loop's integrator absorbs and that appears at DC only.
  At rest the excitation would reverse the velocity at every zero crossing:
  the friction then acts like a relay (a large, odd, excitation-dependent
  distortion on exactly the excited odd lines) and biases the FRF at low
  frequencies. The velocity must exceed the peak velocity of the excitation's
  response (:func:`predict_excitation_velocity` checks it on a model). In
  steady state the loop tracks the ramp without error (the loop is of type 2),
  so ``y - r = -e`` contains the excitation's response only.

Closed-loop estimate
--------------------
``P = Y / U`` with ``Y`` the DFT of ``y - r = -e`` and ``U`` the DFT of the
*measured* command u, both averaged over the periods before the ratio: the
feedforward f, periodic and independent of the noise, is the instrument, so
``Y / U = (Y / F) / (U / F)`` is consistent (the noise that the feedback feeds
from y back into u averages out; a ratio per period would be biased). The
measured u is used rather than the controller model ``u = C e + f``: it is
what the drive was commanded, including the actuator clip, and it does not
rely on the controller running exactly the Tustin PID of the configuration.
"""

from dataclasses import dataclass, field, replace
import math
import time

import numpy as np
from scipy.ndimage import median_filter
from scipy.optimize import least_squares
from scipy.signal import cont2discrete

from .nominal import _continuous, discrete_frequency_response, NominalModel

__all__ = ['IdentificationError', 'ExcitationDesign', 'Excitation', 'design_excitation',
           'predict_excitation_velocity', 'FrfEstimate', 'estimate_frf',
           'IdentificationResult', 'fit_nominal_model', 'fit_rigid_and_modes', 'identify']


class IdentificationError(ValueError):
    """The data do not support an identification (the message says why)."""


@dataclass(frozen=True)
class ExcitationDesign:
    """
    The plan of one excitation trial.

    Attributes
    ----------
    sample_time : float
        Ts [s].
    period_samples : int
        Samples per period Np (the DFT length); line k is at ``k / (Np Ts)`` Hz.
    periods : int
        Periods analysed P (after the transient period).
    lines : tuple of int
        Excited DFT bins.
    detection_lines : tuple of int
        Odd bins inside the band left unexcited (random-odd design).
    amplitudes : tuple of float
        Amplitude of each line in f [A].
    phases : tuple of float
        Phase of each line [rad].
    velocity : float
        Velocity of the move [m/s].
    start : float
        Reference at the first sample [m].
    ramp_samples : int
        Samples of the smooth velocity ramp at the start (inside the transient
        period) and of the ramp down after the last period.
    i_max : float
        Saturation current the amplitude was chosen for [A].
    u_max : float
        Actuator limit [A].
    peak : float
        Peak of the multisine f [A].

    """

    sample_time: float
    period_samples: int
    periods: int
    lines: tuple
    detection_lines: tuple
    amplitudes: tuple
    phases: tuple
    velocity: float
    start: float
    ramp_samples: int
    i_max: float
    u_max: float
    peak: float

    @property
    def frequencies(self):
        """Frequencies of the excited lines [Hz]."""
        return np.asarray(self.lines, dtype=float) / (self.period_samples * self.sample_time)

    @property
    def transient_samples(self):
        """Return the samples discarded before the first analysed period (one period)."""
        return self.period_samples

    @property
    def samples(self):
        """Return the number of samples of the whole trial N."""
        return (self.periods + 1) * self.period_samples + self.ramp_samples

    @property
    def crest_factor(self):
        """Peak over rms of one period of f."""
        f = self.multisine()
        return float(np.max(np.abs(f)) / np.sqrt(np.mean(f * f)))

    def multisine(self):
        """One period of the multisine [A], shape ``(Np,)``."""
        k = np.arange(self.period_samples)
        out = np.zeros(self.period_samples)
        for line, amp, ph in zip(self.lines, self.amplitudes, self.phases):
            out += amp * np.cos(2.0 * np.pi * line * k / self.period_samples + ph)
        return out

    def as_dict(self):
        """Summary for logs and results (no arrays)."""
        f = self.frequencies
        return {'period_samples': self.period_samples, 'periods': self.periods,
                'lines': len(self.lines), 'band_hz': [float(f[0]), float(f[-1])],
                'peak': self.peak, 'crest_factor': self.crest_factor,
                'velocity': self.velocity, 'samples': self.samples}


@dataclass
class Excitation:
    """
    One excitation trial: its plan, reference and feedforward.

    Attributes
    ----------
    design : ExcitationDesign
        The plan (give it to :func:`estimate_frf` with the records).
    r : numpy.ndarray
        Reference [m], shape ``(N,)``.
    f : numpy.ndarray
        Feedforward [A], shape ``(N,)``.

    """

    design: ExcitationDesign
    r: np.ndarray
    f: np.ndarray


def design_excitation(sample_time, i_max, u_max, band_hz=(5.0, 950.0), period_samples=2000,
                      periods=4, peak_fraction=0.1, lines='odd', knee_hz=200.0,
                      velocity=0.03, start=0.0, ramp_samples=400, seed=0):
    """
    Plan a periodic multisine excitation trial on a constant-velocity move.

    Parameters
    ----------
    sample_time : float
        Ts [s].
    i_max : float
        Configured saturation current [A] (the near-linear range is a fraction of it).
    u_max : float
        Actuator limit [A].
    band_hz : tuple of float
        Lowest and highest excited frequency [Hz], below Nyquist.
    period_samples : int
        Samples per period Np; the line spacing is ``1 / (Np Ts)`` (``2 / (Np Ts)``
        with odd lines).
    periods : int
        Periods to analyse P, >= 3 (one more, the transient period, is run first).
    peak_fraction : float
        Peak of f relative to ``min(i_max, u_max)``, in (0, 0.5]; see the module
        docstring for the resulting gain error (~0.35 % at 0.1).
    lines : str
        ``odd`` (random-odd: odd bins, one of every four left out as a detection
        line of the nonlinear distortion) or ``all``.
    knee_hz : float
        Amplitude per line proportional to frequency below this, flat above [Hz];
        0 gives a flat spectrum.
    velocity : float
        Velocity of the move [m/s], nonzero (sign = direction).
    start : float
        Position of the first sample [m] (where the stage is).
    ramp_samples : int
        Length of the velocity ramps [samples], at most one period.
    seed : int
        Seed of the choice of the left-out odd lines.

    Returns
    -------
    Excitation
        Plan, r and f of the trial.

    Raises
    ------
    ValueError
        On an invalid parameter.

    """
    ts = float(sample_time)
    if not (math.isfinite(ts) and ts > 0.0):
        raise ValueError(f'sample_time = {sample_time!r} must be finite and > 0')
    if not (i_max > 0.0) or not (math.isfinite(u_max) and u_max > 0.0):
        raise ValueError('i_max and u_max must be > 0 (u_max finite)')
    np_ = int(period_samples)
    if np_ < 16:
        raise ValueError(f'period_samples = {period_samples!r} must be >= 16')
    if int(periods) < 3:
        raise ValueError(f'periods = {periods!r} must be >= 3 (the variance needs a spread)')
    if not (0.0 < peak_fraction <= 0.5):
        raise ValueError(f'peak_fraction = {peak_fraction!r} must be in (0, 0.5]')
    if lines not in ('odd', 'all'):
        raise ValueError(f'lines = {lines!r} must be odd or all')
    if not (math.isfinite(velocity) and velocity != 0.0):
        raise ValueError(f'velocity = {velocity!r} must be finite and nonzero')
    ramp = int(ramp_samples)
    if not (0 < ramp <= np_):
        raise ValueError(f'ramp_samples = {ramp_samples!r} must be in [1, period_samples]')
    f_lo, f_hi = (float(v) for v in band_hz)
    df = 1.0 / (np_ * ts)
    nyquist = 0.5 / ts
    if not (0.0 < f_lo < f_hi < nyquist):
        raise ValueError(f'band_hz = {list(band_hz)} must satisfy 0 < low < high < {nyquist} Hz')
    bins = np.arange(max(int(math.ceil(f_lo / df)), 1), int(math.floor(f_hi / df)) + 1)
    bins = bins[bins < np_ // 2]
    if lines == 'odd':
        bins = bins[bins % 2 == 1]
        # Random-odd: one odd line of every group of four stays unexcited (the choice
        # within the group is random, seeded); there the odd nonlinear distortion
        # shows without the signal (see estimate_frf).
        rng = np.random.default_rng(seed)
        groups = np.arange(bins.size) // 4
        drop = np.array([rng.integers(0, 4) for _ in range(groups[-1] + 1)])
        keep = (np.arange(bins.size) % 4) != drop[groups]
        keep[0] = keep[-1] = True    # the band's edges stay excited
        detection = bins[~keep]
        bins = bins[keep]
    else:
        detection = bins[:0]
    if bins.size < 4:
        raise ValueError(f'the band {list(band_hz)} Hz holds only {bins.size} lines at a '
                         f'spacing of {df:g} Hz: widen it or lengthen the period')
    freq = bins * df
    shape = np.minimum(freq / knee_hz, 1.0) if knee_hz > 0.0 else np.ones(bins.size)
    # Schroeder phases for a flat spectrum, generalised to a shaped one through the
    # cumulative power (low crest factor without an iterative search).
    power = shape ** 2 / np.sum(shape ** 2)
    cum = np.concatenate([[0.0], np.cumsum(power)[:-1]])
    phases = -2.0 * np.pi * np.cumsum(cum)
    phases = _reduce_crest_factor(np_, bins, shape, phases)
    spectrum = np.zeros(np_ // 2 + 1, dtype=complex)
    spectrum[bins] = 0.5 * np_ * shape * np.exp(1j * phases)
    one = np.fft.irfft(spectrum, n=np_)
    peak = float(peak_fraction * min(i_max, u_max))
    scale = peak / np.max(np.abs(one))
    design = ExcitationDesign(
        sample_time=ts, period_samples=np_, periods=int(periods),
        lines=tuple(int(b) for b in bins), detection_lines=tuple(int(b) for b in detection),
        amplitudes=tuple(float(a) for a in shape * scale),
        phases=tuple(float(p) for p in np.mod(phases, 2.0 * np.pi)), velocity=float(velocity),
        start=float(start), ramp_samples=ramp, i_max=float(i_max), u_max=float(u_max),
        peak=peak)
    n_per = (design.periods + 1) * np_
    f = np.zeros(design.samples)
    f[:n_per] = np.tile(one * scale, design.periods + 1)
    return Excitation(design=design, r=_reference(design), f=f)


def _reduce_crest_factor(np_, bins, amplitudes, phases, iterations=60):
    """
    Lower the crest factor by clipping and restoring the amplitude spectrum.

    The iteration of Van der Ouderaa et al. (1988): clip the time signal at a
    fraction of its peak, keep the phases of the clipped signal's spectrum at
    the excited lines and their planned amplitudes. Returns the best phases seen.
    """
    def signal(ph):
        spec = np.zeros(np_ // 2 + 1, dtype=complex)
        spec[bins] = amplitudes * np.exp(1j * ph)
        return np.fft.irfft(spec, n=np_)

    best, best_cf = phases, math.inf
    for _ in range(iterations):
        x = signal(phases)
        peak, rms = np.max(np.abs(x)), np.sqrt(np.mean(x * x))
        if peak / rms < best_cf:
            best, best_cf = phases, peak / rms
        level = 0.5 * (peak + 1.4 * rms)   # clip between the peak and a crest of 1.4
        phases = np.angle(np.fft.rfft(np.clip(x, -level, level))[bins])
    return np.asarray(best, dtype=float)


def _reference(design):
    """Rest, a smooth ramp to ``velocity``, constant velocity, a ramp down to rest."""
    ts, ramp, n = design.sample_time, design.ramp_samples, design.samples
    n_move = n - ramp  # ramp down over the last ramp samples
    s = np.arange(ramp + 1) / ramp
    blend = 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5   # C2 velocity ramp 0 -> 1
    vel = np.ones(n)
    vel[:ramp + 1] = blend
    vel[n_move - 1:] = blend[::-1][:n - n_move + 1]
    vel[0] = 0.0
    pos = design.start + design.velocity * ts * np.concatenate([[0.0], np.cumsum(vel[:-1])])
    return pos


def predict_excitation_velocity(excitation, sp):
    """
    Peak velocity of the excitation's own response, predicted with a model [m/s].

    Parameters
    ----------
    excitation : Excitation
        The planned trial.
    sp : wirebonder_ff.core.sensitivity.ProcessSensitivity
        A model of SP from f to y (the nominal one is good enough).

    Returns
    -------
    float
        ``max |d/dt (SP f)|`` over the analysed periods [m/s]; the move's
        ``velocity`` should exceed it (no velocity reversal, so Coulomb friction
        stays a constant force).

    """
    d = excitation.design
    y = sp.apply(excitation.f)
    v = np.diff(y) / d.sample_time
    seg = v[d.transient_samples:d.transient_samples + d.periods * d.period_samples]
    return float(np.max(np.abs(seg)))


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


def _signals(record):
    sig = getattr(record, 'signals', record)
    sig = np.asarray(sig, dtype=float)
    if sig.ndim != 2 or sig.shape[0] not in (5, 6):
        raise IdentificationError(f'a record must have the rows r, y, e, f, u (and '
                                  f'u_applied); got shape {sig.shape}')
    sig = sig[:5]
    meta = getattr(record, 'meta', {}) or {}
    if meta.get('aborted'):
        raise IdentificationError(f'excitation trial {meta.get("trial_id")} was aborted: '
                                  f'{meta.get("abort_reason", "")}')
    if meta.get('saturated', 0):
        raise IdentificationError(f'{meta["saturated"]} samples of the excitation trial were '
                                  'clipped at u_max: lower peak_fraction')
    bad = sum(int(meta.get(k, 0)) for k in ('rejected', 'lost', 'late'))
    if bad:
        raise IdentificationError(f'{bad} rejected, lost or late samples in an excitation '
                                  'trial: the periods are no longer comparable')
    return sig


def estimate_frf(design, records, min_periods=3, max_u_fraction=0.3):
    """
    Estimate the plant FRF from the records of excitation trials.

    Parameters
    ----------
    design : ExcitationDesign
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
                            servo_rate_hz=1.0 / self.sample_time)

    def as_parameters(self):
        """
        Return the identified model as ``ilc_learner`` parameter values.

        Returns
        -------
        dict
            ``model.mass`` [kg], ``model.damping`` [N s/m] (with the configured
            Kf), ``model.flex_frequency_hz`` [Hz] and ``model.flex_damping`` [-]
            (lists, possibly empty), ``model.delay_samples``.

        """
        return {'model.mass': float(self.mass), 'model.damping': float(self.damping),
                'model.flex_frequency_hz': [float(f) for f, _ in self.flex_modes],
                'model.flex_damping': [float(z) for _, z in self.flex_modes],
                'model.delay_samples': int(self.delay_samples)}

    def as_dict(self):
        """Return the results.json entry ``identification``."""
        return {'mass_over_kf': float(self.mass_over_kf),
                'damping_over_kf': float(self.damping_over_kf),
                'flex_modes': [{'frequency_hz': float(f), 'damping': float(z)}
                               for f, z in self.flex_modes],
                'fit_error': float(self.fit_error), 'seconds': float(self.seconds)}


def _model_frf(theta, n_modes, freqs, ts):
    """ZOH FRF of the parametrised model; theta = [log a2, a1 / a2, (log wn, log z)...]."""
    a2 = math.exp(theta[0])
    a1 = theta[1] * a2
    wns = [math.exp(theta[2 + 2 * i]) for i in range(n_modes)]
    zetas = [math.exp(theta[3 + 2 * i]) for i in range(n_modes)]
    ad, bd, cd, dd, _ = cont2discrete(_continuous(a2, a1, wns, zetas), ts, method='zoh')
    return discrete_frequency_response((ad, bd, cd, dd), freqs, ts)


def _fit(theta0, n_modes, freqs, g, weight, ts, bounds):
    def residual(theta):
        r = (_model_frf(theta, n_modes, freqs, ts) - g) * weight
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


def fit_nominal_model(est, motor_constant, max_delay=3, **options):
    """
    Fit the model with an integer input delay of 0 .. ``max_delay`` samples.

    For every candidate delay ``nd`` the measured FRF is advanced by it
    (``P e^{j w Ts nd}``) and :func:`fit_rigid_and_modes` fits the rest; the fit
    with the smallest weighted misfit (``chi2``) among those not refused wins.
    A computational or drive delay is a pure phase lag ``w Ts nd`` that neither
    the rigid body nor a flexible mode can mimic.

    Parameters
    ----------
    est : FrfEstimate
        The measured FRF.
    motor_constant : float
        Configured Kf [N/A].
    max_delay : int
        Largest delay tried [samples], >= 0.
    **options
        Passed to :func:`fit_rigid_and_modes`.

    Returns
    -------
    IdentificationResult
        With ``delay_samples``; ``frf`` is the measurement as given and
        ``model_frf`` includes the delay.

    Raises
    ------
    IdentificationError
        When every candidate delay is refused (the zero-delay reason).

    """
    best, first_error = None, None
    lag = np.exp(-2j * np.pi * np.asarray(est.frequencies, dtype=float) * est.sample_time)
    for nd in range(int(max_delay) + 1):
        shifted = replace(est, frf=np.asarray(est.frf) / lag ** nd)
        try:
            res = fit_rigid_and_modes(shifted, motor_constant, **options)
        except IdentificationError as err:
            # Report the zero-delay reason, unless it is only the symptom of a
            # wrong delay (a low-frequency phase that is not a mass's).
            if first_error is None or 'not that of a mass' in str(first_error):
                first_error = err
            continue
        if best is None or res.chi2 < best.chi2:
            res.delay_samples = nd
            best = res
    if best is None:
        raise first_error
    best.frf = np.asarray(est.frf)
    best.model_frf = best.model_frf * lag ** best.delay_samples
    return best


def fit_rigid_and_modes(est, motor_constant, max_modes=3, min_snr=10.0, max_fit_error=0.1,
                        order_gain=0.2, edge_fraction=0.03, min_zeta=1e-3, max_zeta=0.5):
    """
    Fit m/Kf, d/Kf and up to ``max_modes`` flexible modes to a measured FRF.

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

    Parameters
    ----------
    est : FrfEstimate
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

    Returns
    -------
    IdentificationResult
        The fit (``seconds`` is 0; :func:`identify` fills it in).

    Raises
    ------
    IdentificationError
        Non-finite data, SNR too low, misfit too large, a mode at the band edge.

    """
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
    ts = est.sample_time
    std = _smoothed_std(est)
    weight = 1.0 / std
    w = 2.0 * np.pi * freqs
    # Rigid body from the lowest fifth of the band.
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
    band = (freqs[0], freqs[-1])
    wn_lo, wn_hi = 2.0 * np.pi * 0.5 * band[0], 2.0 * np.pi * 0.5 / ts * 0.999
    sol = _fit(theta, 0, freqs, g, weight, ts, (lo_b, hi_b))
    best = (sol, 0)
    costs = [2.0 * sol.cost]
    for n in range(1, int(max_modes) + 1):
        prev_sol, prev_n = best
        if prev_n != n - 1:
            break
        model = _model_frf(prev_sol.x, prev_n, freqs, ts)
        dev = np.abs(g / model)
        # Peak of the deviation where the data are good (SNR >= 3).
        dev = np.where(est.snr >= 3.0, dev, 0.0)
        known = [math.exp(prev_sol.x[2 + 2 * i]) / (2 * np.pi) for i in range(prev_n)]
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
        sol = _fit(theta, n, freqs, g, weight, ts, bounds)
        cost = 2.0 * sol.cost
        costs.append(cost)
        if costs[-2] - cost > max(order_gain * costs[-2], 20.0):
            best = (sol, n)
    sol, n = best
    theta = sol.x
    model = _model_frf(theta, n, freqs, ts)
    good = est.snr >= 10.0
    fit_error = float(np.sqrt(np.mean(np.abs(model[good] - g[good]) ** 2
                                      / np.abs(g[good]) ** 2)))
    modes = sorted((math.exp(theta[2 + 2 * i]) / (2.0 * np.pi), math.exp(theta[3 + 2 * i]))
                   for i in range(n))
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
    a2 = math.exp(theta[0])
    dof = max(2 * freqs.size - theta.size, 1)
    chi2 = 2.0 * sol.cost / dof
    pstd = {}
    try:
        jac = sol.jac
        cov = np.linalg.inv(jac.T @ jac) * max(chi2, 1.0)
        sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
        pstd['mass_over_kf'] = float(a2 * sd[0])
        pstd['damping_over_kf'] = float(math.hypot(a2 * sd[1], theta[1] * a2 * sd[0]))
        for i, (fk, zk) in enumerate(modes):
            pstd[f'mode{i}_frequency_hz'] = float(fk * sd[2 + 2 * i])
    except np.linalg.LinAlgError:
        pass
    return IdentificationResult(
        mass_over_kf=a2, damping_over_kf=float(theta[1] * a2), flex_modes=modes,
        fit_error=fit_error, frequencies=freqs, frf=g, frf_std=np.asarray(est.frf_std),
        model_frf=model, motor_constant=float(motor_constant), sample_time=ts, chi2=chi2,
        order_costs=costs, parameter_std=pstd)


def identify(design, records, motor_constant, **fit_options):
    """
    FRF estimate and model fit from excitation records, timed.

    Parameters
    ----------
    design : ExcitationDesign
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
    IdentificationError
        When the data do not support a fit (see :func:`estimate_frf`,
        :func:`fit_nominal_model`).

    """
    t0 = time.perf_counter()
    est = estimate_frf(design, records)
    result = fit_nominal_model(est, motor_constant, **fit_options)
    result.seconds = time.perf_counter() - t0
    return result
