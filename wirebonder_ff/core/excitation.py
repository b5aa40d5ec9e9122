"""
Excitation trials for the identification: a periodic multisine on a slow move.

:func:`design_excitation` plans one trial: a periodic multisine feedforward
f [A] on a slow constant-velocity reference r [m] (an :class:`Excitation`
made from an :class:`ExcitationDesign`); :func:`predict_excitation_velocity`
checks on a model that the move is fast enough.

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
  measure it: :func:`~wirebonder_ff.core.frf.estimate_frf` adds it to the
  variance, which matters at low frequencies, where the loop gain makes U
  small (``U = S F``) and an input disturbance weighs ``|P C|`` times more. The grid (2 Hz at the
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
"""

from dataclasses import dataclass
import math

import numpy as np

__all__ = ['ExcitationDesign', 'Excitation', 'design_excitation',
           'predict_excitation_velocity']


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
        The plan (give it to :func:`~wirebonder_ff.core.frf.estimate_frf` with the records).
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
