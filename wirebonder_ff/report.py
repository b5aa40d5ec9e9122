"""
The output of ``reproduce``: ``results.json``, ``signals.npz`` and ``report.md``.

:func:`write_results` writes the results of
:func:`wirebonder_ff.reproduce.run_experiment` (keys: docs/contracts.md,
results.json) and the Fig. 4 signals; :func:`write_report` the report with the
targets table (:func:`target_rows`), the headline numbers and the figures of
:mod:`wirebonder_ff.figures`.
"""

import json
import math
from pathlib import Path

import numpy as np

from .figures import FIGURES
from .identify_report import identification_section

__all__ = ['write_results', 'write_report', 'target_rows', 'targets_table']


def _jsonable(obj):
    """Convert numpy types, tuples and paths to JSON types; non-finite floats to None."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, np.ndarray)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, Path):
        return str(obj)
    if obj is None or isinstance(obj, str):
        return obj
    raise TypeError(f'cannot write {type(obj).__name__} to JSON')


def write_results(results, output_dir):
    """
    Write ``results.json`` and ``signals.npz``.

    Parameters
    ----------
    results : dict
        Results of :func:`wirebonder_ff.reproduce.run_experiment`.
    output_dir : pathlib.Path
        Output directory (exists).

    Returns
    -------
    pathlib.Path
        Path of ``results.json``.

    """
    data = {k: v for k, v in results.items() if k != 'signals'}
    path = output_dir / 'results.json'
    path.write_text(json.dumps(_jsonable(data), indent=1, allow_nan=False) + '\n',
                    encoding='utf-8')
    np.savez_compressed(output_dir / 'signals.npz', **results['signals'])
    return path


def _shown(value, kind):
    """Format a measured value for a table."""
    if value is None:
        return 'n/a'
    if kind == 'signed':
        return f'{100.0 * value:+.3g} %'
    if kind == 'percent':
        return f'{100.0 * value:.3g} %'
    return f'{value:.3g}'


def target_rows(results):
    """
    Return the rows ``(what, measured, target, met)`` of the results table.

    Parameters
    ----------
    results : dict
        Results of :func:`wirebonder_ff.reproduce.run_experiment`.

    Returns
    -------
    list of tuple of str
        One row per target; ``met`` is yes, no or ``-`` (not measured here).

    """
    met = {True: 'yes', False: 'NO', None: '-'}
    return [(t['what'], _shown(t['measured'], t['kind']), t['target'], met[t['met']])
            for t in results['targets']]


def _format_table(header, rows, markdown=False):
    """Return a plain (aligned) or markdown table as text."""
    if markdown:
        lines = [header, ('---',) * len(header)] + list(rows)
        return '\n'.join('| ' + ' | '.join(c.replace('|', '\\|') for c in row) + ' |'
                         for row in lines)
    widths = [max(len(row[i]) for row in [header] + list(rows)) for i in range(len(header))]
    lines = [header, tuple('-' * w for w in widths)] + list(rows)
    return '\n'.join(' | '.join(c.ljust(w) for c, w in zip(row, widths)).rstrip()
                     for row in lines)


_HEADER = ('what', 'measured', 'target', 'met')


def _key_numbers(results):
    """Return ``(quantity, value)`` rows of the headline numbers for the report."""
    n, w, lin = results['noilc'], results['wiener_fit'], results['linear_fit']
    truth, flex, ext = results['truth'], results['task_flexibility'], results['extrapolation']
    phi = 'inf (linear)' if w['phi'] is None else f'{w["phi"]:.5g} A'
    return [
        ('noise floor (rms of S v)', f'{n["noise_floor_rms"]:.3e} m'),
        ('NOILC rms error, first / last trial',
         f'{n["rms_error"][0]:.3e} m / {n["rms_error"][-1]:.3e} m'),
        ('first NOILC trial within 1.5 x floor (0-based)', str(n['trials_to_floor'])),
        ('Wiener fit theta1, theta2 (truth)',
         f'{w["theta"][0]:.5g} A s/m, {w["theta"][1]:.5g} A s^2/m '
         f'({truth["theta1"]:.5g}, {truth["theta2"]:.5g})'),
        ('Wiener fit phi (truth i_max)', f'{phi} ({truth["phi"]:.5g} A)'),
        ('phi / max|f_NOILC| (paper 1.89)', _shown(w['phi_over_peak_noilc'], 'ratio')),
        ('linear fit theta1, theta2', f'{lin["theta"][0]:.5g} A s/m, {lin["theta"][1]:.5g} '
                                      'A s^2/m'),
        ('relative cost, Wiener / linear', f'{w["relative_cost"]:.3e} / '
                                           f'{lin["relative_cost"]:.3e}'),
        ('training task rms, NOILC / linear / Wiener',
         ' / '.join(f'{results["training"][f"rms_error_{m}"]:.3e}'
                    for m in ('noilc', 'linear', 'wiener')) + ' m'),
        ('theta2 spread, linear / Wiener', f'{_shown(flex["spread_linear"], "percent")} / '
                                           f'{_shown(flex["spread_wiener"], "percent")}'),
        ('extrapolation mean rms, linear / Wiener',
         f'{ext["rms_error_linear"]:.3e} m / {ext["rms_error_wiener"]:.3e} m'),
        ('wall time of the experiment', f'{results["seconds"]:.1f} s'),
    ]


def _inverse_note(m):
    """Return what the bases column says of a simulated inverse ('' for rows)."""
    if m.get('inverse') != 'simulated':
        return ''
    lag = m.get('fitted_current_lag') or 0.0
    return ' (simulated inverse' + (f', current-loop lag {lag * 1e6:.3g} us' if lag > 0.0
                                    else '') + ')'


def _model_rows(results):
    """Return one row per fitted feedforward model (results.json ``models``)."""
    rows = []
    for name, m in results.get('models', {}).items():
        cv = m.get('cv', {})
        rows.append((name + (' (best)' if name == results.get('best_model') else ''),
                     '+'.join(m['bases']) + _inverse_note(m),
                     m['nonlinearity'], str(m['n_parameters']),
                     f'{m["relative_cost"]:.3e}', _shown(cv.get('relative'), 'ratio'),
                     _shown(m['extrapolation_rms'], 'rms'),
                     _shown(m['extrapolation_over_linear'], 'ratio'),
                     _shown(m['extrapolation_over_floor'], 'ratio'),
                     _shown(m['spread'], 'percent')))
    return rows


# The cost of a simulated inverse is its closed loop's output error (not through SP_hat).
_MODEL_HEADER = ('model', 'bases', 'h', 'parameters', 'cost K / ||SP f||^2', 'cross-validated',
                 'extrapolation rms', '/ linear', '/ noise floor', 'spread of theta_acc')


def _models_section(results):
    """Return the report lines of the feedforward models (none without models)."""
    if not results.get('models'):
        return []
    choice = results.get('model_choice', {})
    return ['## Feedforward models (fit.candidates)', '',
            f'Chosen: **{results["best_model"]}**, by {choice.get("criterion", "-")}. '
            'Extrapolation on the extrapolation references (not used for fitting); spread '
            'of the acceleration theta relearned by ILC-BF per flexibility reference, '
            f'measured for {", ".join(choice.get("ilc_bf_models", []))} ("-": not run).', '',
            _format_table(_MODEL_HEADER, _model_rows(results), markdown=True), '']


def write_report(results, output_dir):
    """
    Write ``report.md``: configuration, results table and the four figures.

    Parameters
    ----------
    results : dict
        Results of :func:`wirebonder_ff.reproduce.run_experiment`.
    output_dir : pathlib.Path
        Output directory holding the figures.

    Returns
    -------
    pathlib.Path
        Path of ``report.md``.

    """
    parts = [
        "# wirebonder_ff: reproduction of the paper's experiment", '',
        f'- configuration: `{results["config"]}`',
        f'- mode: {results["mode"]}; wirebonder_ff {results["version"]}',
        f'- wall time: {results["seconds"]:.1f} s', '',
        '## Targets (docs/method.md)', '',
        targets_table(results, markdown=True), '',
        '## Headline numbers', '',
        _format_table(('quantity', 'value'), _key_numbers(results), markdown=True), '',
        *_models_section(results),
        '## Figures', '']
    for key, (name, caption) in FIGURES.items():
        if key == 'fig5b' and not results.get('models'):
            continue
        parts += [f'![Fig. {key[3:]}]({name})', '', f'*{caption}*', '']
    parts += identification_section(results, output_dir)
    path = output_dir / 'report.md'
    path.write_text('\n'.join(parts), encoding='utf-8')
    return path


def targets_table(results, markdown=False):
    """Return the targets table (:func:`target_rows`) as plain or markdown text."""
    return _format_table(_HEADER, target_rows(results), markdown=markdown)
