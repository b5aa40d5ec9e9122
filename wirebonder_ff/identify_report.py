"""
The identification step of ``reproduce`` and its Bode figure.

:func:`identification_step` runs the driver's ``identify()`` (the learner's
excitation trials, FRF and fit: ``OfflineDriver.identify`` offline, the
``/ilc_learner/identify`` service through the node set) and returns the
results.json entry ``identification`` {mass_over_kf, damping_over_kf,
flex_modes: [{frequency_hz, damping}], current_loop_hz, fit_error, seconds, force_ripple}
with the truth
it is compared to, plus the data of the Bode figure. The identified model is the
learner's from then on: the paper's experiment runs on it.

:func:`fig_bode` draws the measured plant FRF with its 95 % confidence band,
the fitted model and the simulated truth (its linear part, delay included;
``reproduce`` reads the truth for the figure and the errors only, never for the
identification).
"""

import math
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
import numpy as np

from .core.config import nominal_model_from
from .core.frf import IdentificationError
from .core.learning import LearningError
from .core.nominal import NominalModel
from .truth import truth_frf

__all__ = ['BODE_FIGURE', 'identification_step', 'identified_model', 'bode_signals',
           'fig_bode', 'write_bode', 'identification_section']

#: File name and caption of the Bode figure.
BODE_FIGURE = ('fig_identification_bode.png',
               'Identification: plant FRF from the command u to the encoder y measured with '
               'the out-and-back multisine excitation (95 % confidence band), the fitted '
               'nominal model and the simulated truth (its linear part).')

_KEYS = ('mass_over_kf', 'damping_over_kf', 'flex_modes', 'current_loop_hz', 'fit_error',
         'seconds', 'force_ripple')


def identification_step(config, driver, progress):
    """
    Identify the nominal model through the driver, if it can.

    Parameters
    ----------
    config : wirebonder_ff.core.config.Config
        The configuration (the truth is read for the errors and the figure).
    driver : object
        A reproduce driver; used when it has ``identify()`` returning a dict
        with the keys of results.json ``identification`` (and optionally
        ``bode``: ``frequencies`` [Hz], ``frf``, ``frf_std``, ``model_frf`` [m/A]).
    progress : callable
        ``progress(message)``.

    Returns
    -------
    summary : dict or None
        results.json ``identification`` (``refused`` with the reason when the
        data did not support a fit; None when the driver cannot identify).
    bode : dict or None
        Data of :func:`fig_bode`.

    """
    if not hasattr(driver, 'identify'):
        progress('      the driver cannot identify: the configured nominal model is used')
        return None, None
    p = config.plant
    truth = {'mass_over_kf': p.mass / p.motor_constant,
             'damping_over_kf': p.damping / p.motor_constant,
             'flex_modes': ([{'frequency_hz': p.flex_frequency_hz, 'damping': p.flex_damping}]
                            if p.flex_frequency_hz > 0.0 else []),
             'current_loop_hz': p.current_loop_bandwidth_hz,
             'force_ripple': {'period': p.ripple_period, 'amplitude': p.ripple_amplitude,
                              'phase': p.ripple_phase}}
    try:
        out = dict(driver.identify())
    except (IdentificationError, LearningError) as err:
        progress(f'      identification refused: {err}')
        est = getattr(err, 'frf', None)
        bode = None if est is None else {'frequencies': est.frequencies, 'frf': est.frf,
                                         'frf_std': est.frf_std, 'model_frf': None}
        return {**dict.fromkeys(_KEYS), 'refused': str(err), 'truth': truth}, \
            _with_truth(config, bode)
    bode = out.pop('bode', None)
    summary = {k: out.get(k) for k in _KEYS}
    summary['delay_samples'] = out.get('delay_samples')
    summary['truth'] = truth
    summary['mass_over_kf_error'] = summary['mass_over_kf'] / truth['mass_over_kf'] - 1.0
    if truth['flex_modes'] and summary['flex_modes']:
        f_true = truth['flex_modes'][0]['frequency_hz']
        near = min((m['frequency_hz'] for m in summary['flex_modes']),
                   key=lambda f: abs(f - f_true))
        summary['flex_frequency_error'] = near / f_true - 1.0
    progress(f'      m/Kf {summary["mass_over_kf"]:.5g} A s^2/m '
             f'({100 * summary["mass_over_kf_error"]:+.2f} % off the truth), modes '
             f'{[round(m["frequency_hz"], 1) for m in summary["flex_modes"]]} Hz, '
             f'fit error {summary["fit_error"]:.3g}')
    ripple = summary.get('force_ripple')
    if ripple and ripple['found']:
        progress(f'      force ripple found: {100 * ripple["amplitude"]:.3g} % over '
                 f'{1e3 * ripple["period"]:.5g} mm (explains {100 * ripple["explained"]:.3g} % '
                 'of the non-periodic error); the ripple models take its period')
    return summary, _with_truth(config, bode)


def _with_truth(config, bode):
    if bode is None:
        return None
    freqs = np.asarray(bode['frequencies'], dtype=float)
    return {**bode, 'truth_frf': truth_frf(config, freqs)}


def identified_model(config, summary):
    """
    Return the learner's model after :func:`identification_step`.

    The identified one (configured Kf) when ``summary`` holds a fit, else the
    configured ``model.*`` (:func:`~wirebonder_ff.core.config.nominal_model_from`).
    """
    values = config['ilc_learner']
    rate = config['controller']['servo_rate_hz']
    if not summary or summary.get('mass_over_kf') is None:
        return nominal_model_from(values, rate)
    kf = values['model.motor_constant']
    modes = summary.get('flex_modes') or []
    return NominalModel(mass=kf * summary['mass_over_kf'], motor_constant=kf,
                        damping=kf * summary['damping_over_kf'],
                        flex_frequency_hz=tuple(m['frequency_hz'] for m in modes),
                        flex_damping=tuple(m['damping'] for m in modes), servo_rate_hz=rate,
                        delay_samples=int(summary.get('delay_samples') or 0),
                        current_loop_hz=float(summary.get('current_loop_hz') or 0.0))


def bode_signals(bode):
    """Return the Bode data as ``bode_*`` arrays for signals.npz (empty without)."""
    if bode is None:
        return {}
    return {f'bode_{k}': np.asarray(v) for k, v in bode.items() if v is not None}


def fig_bode(path, frequencies, frf, frf_std, model_frf=None, truth_frf=None):
    """
    Bode plot of the identification: measured FRF with its band, model, truth.

    Parameters
    ----------
    path : str or pathlib.Path
        PNG to write.
    frequencies : numpy.ndarray
        Line frequencies [Hz].
    frf, frf_std : numpy.ndarray
        Measured FRF [m/A] (complex) and its standard deviation [m/A].
    model_frf, truth_frf : numpy.ndarray, optional
        Fitted model and simulated truth at the lines [m/A].

    Returns
    -------
    pathlib.Path or str
        ``path``.

    """
    f = np.asarray(frequencies, dtype=float)
    g = np.asarray(frf, dtype=complex)
    band = 1.96 * np.asarray(frf_std, dtype=float)
    fig = Figure(figsize=(7.0, 5.5))
    FigureCanvasAgg(fig)
    ax_m, ax_p = fig.subplots(2, 1, sharex=True)
    mag = np.abs(g)
    ax_m.fill_between(f, np.maximum(mag - band, mag * 1e-3), mag + band, color='C0',
                      alpha=0.25, linewidth=0, label='measured, 95 % band')
    ax_m.loglog(f, mag, '.', color='C0', markersize=2.5, label='measured')
    ax_p.semilogx(f, np.degrees(np.unwrap(np.angle(g))), '.', color='C0', markersize=2.5)
    for curve, colour, label in ((model_frf, 'C3', 'fitted model'),
                                 (truth_frf, 'k', 'simulated truth')):
        if curve is None:
            continue
        c = np.asarray(curve, dtype=complex)
        style = '-' if colour == 'C3' else '--'
        ax_m.loglog(f, np.abs(c), style, color=colour, linewidth=1.0, label=label)
        ax_p.semilogx(f, np.degrees(np.unwrap(np.angle(c))), style, color=colour,
                      linewidth=1.0)
    ax_m.set_ylabel('|P| [m/A]')
    ax_p.set_ylabel('phase [deg]')
    ax_p.set_xlabel('frequency [Hz]')
    ax_m.legend(loc='lower left', fontsize=8)
    for ax in (ax_m, ax_p):
        ax.grid(True, which='both', alpha=0.3)
    ax_m.set_title('Plant FRF from u to y')
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    return path


def write_bode(signals, output_dir):
    """
    Write the Bode figure from the ``bode_*`` signals of a reproduce run.

    Returns the path, or None when the run has no identification data.
    """
    freqs = signals.get('bode_frequencies')
    if freqs is None or not len(freqs) or \
            not math.isfinite(float(np.max(np.abs(signals['bode_frf'])))):
        return None
    path = Path(output_dir) / BODE_FIGURE[0]
    return fig_bode(path, freqs, signals['bode_frf'], signals['bode_frf_std'],
                    signals.get('bode_model_frf'), signals.get('bode_truth_frf'))


def identification_section(results, output_dir):
    """
    Return the report's lines on the identification (numbers and the Bode figure).

    Empty when the run did not identify.
    """
    ident = results.get('identification')
    if not ident:
        return []
    lines = ['## Identification of the nominal model', '']
    if ident.get('refused'):
        lines += [f'Refused: {ident["refused"]}; the configured nominal model was used.', '']
    else:
        modes = ', '.join(f'{m["frequency_hz"]:.1f} Hz (damping {m["damping"]:.3g})'
                          for m in ident['flex_modes']) or 'none'
        lines += [f'- m/Kf {ident["mass_over_kf"]:.5g} A s^2/m (truth '
                  f'{ident["truth"]["mass_over_kf"]:.5g}), d/Kf '
                  f'{ident["damping_over_kf"]:.4g} A s/m', f'- flexible modes: {modes}',
                  f'- relative rms misfit {ident["fit_error"]:.3g}, {ident["seconds"]:.2f} s']
        lines += _ripple_lines(ident.get('force_ripple'), ident['truth'].get('force_ripple'))
        lines += ['']
    if (Path(output_dir) / BODE_FIGURE[0]).exists():
        lines += [f'![Identification]({BODE_FIGURE[0]})', '', f'*{BODE_FIGURE[1]}*', '']
    return lines


def _ripple_lines(ripple, truth):
    """Return the report's line on the force ripple the excitation showed (or none)."""
    if not ripple:
        return []
    true = (f'; truth {100 * truth["amplitude"]:.3g} % over {1e3 * truth["period"]:.5g} mm, '
            f'phase {truth["phase"]:.3g} rad' if truth and truth.get('amplitude')
            else '; the truth has none')
    if not ripple['found']:
        return [f'- force ripple: none found (the best period explains '
                f'{100 * ripple["explained"]:.3g} % of the non-periodic error){true}']
    return [f'- force ripple: {100 * ripple["amplitude"]:.3g} % over '
            f'{1e3 * ripple["period"]:.5g} mm, phase {ripple["phase"]:.3g} rad (explains '
            f'{100 * ripple["explained"]:.3g} % of the non-periodic error; the ripple models '
            f'take this period){true}']
