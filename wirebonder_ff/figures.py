"""
Figures of the paper's evaluation (paper Fig. 4-7) from the results of ``reproduce``.

Every figure is drawn with matplotlib's object-oriented API on an Agg canvas
(``matplotlib.backends.backend_agg``): no pyplot state, no display needed. Each
``fig*`` function takes plain numbers and arrays with their units and writes one
PNG; :func:`make_figures` maps the results of
:func:`wirebonder_ff.reproduce.run_experiment` onto them.

Colours and markers follow the paper: NOILC, the pre-existing linear
feedforward (no compensation, ``+``) and the developed Wiener feedforward
(``x``); the reference position and acceleration are drawn scaled, dashed and
dotted.
"""

from collections import Counter
import math
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import FixedLocator, NullFormatter, ScalarFormatter
import numpy as np

from .core.nonlinearity import make_nonlinearity
from .core.saturation import Saturation

__all__ = ['FIGURES', 'fig4_error_feedforward', 'fig5_saturation', 'fig6_landscape',
           'fig5b_models', 'fig7_theta2', 'make_figures']

#: File name and caption of each figure, by key.
FIGURES = {
    'fig4': ('fig4_error_feedforward.png',
             'Fig. 4. Tracking error and feedforward on the training task: NOILC after the '
             'last trial, the pre-existing linear feedforward F(theta) r and the developed '
             'Wiener feedforward h(F(theta) r, phi), both with the parameters of the '
             'control-relevant fit, with the scaled reference position (dashed) and '
             'acceleration (dotted).'),
    'fig5': ('fig5_saturation.png',
             'Fig. 5. Current-force relation normalised to the maximum NOILC current: the '
             'linear relation of the pre-existing feedforward, the saturation curve (13) '
             'with the identified phi, and the simulated truth i_max.'),
    'fig5b': ('fig5b_models_nonlinearity.png',
              'Fig. 5b. Fig. 5 for every feedforward model fitted (fit.candidates): the '
              'identified current-force relation x = h^-1(u) of each model, normalised to '
              'the maximum NOILC current, against the simulated truth g(u) (read for this '
              'figure only; the fit and the choice never see it); the best model bold.'),
    'fig6': ('fig6_cost_landscape.png',
             'Fig. 6. Control-relevant cost K(theta, phi) (10), normalised to '
             '||SP_hat f_NOILC||^2, over the saturation parameter and the mass parameter at '
             'the optimal velocity parameter; x marks the optimum, the dashed line the '
             'valley (best theta2 for each phi).'),
    'fig7': ('fig7_theta2_per_reference.png',
             'Fig. 7. Mass parameter theta2 relearned by ILC-BF per individual reference, '
             'varying distance (left) and peak acceleration (right), for the pre-existing '
             'linear feedforward (+) and the developed Wiener feedforward with phi fixed (x), '
             'normalised to the first pre-existing value.'),
}

_COLOURS = ('C0', 'C3', 'C2', 'C1', 'C4')
_REFERENCE_STYLE = {'color': '0.55', 'linewidth': 1.0}
_DPI = 130


def _new_figure(width, height):
    """Return a Figure attached to an Agg canvas."""
    fig = Figure(figsize=(width, height), layout='constrained')
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path):
    """Write a figure as PNG and return its path."""
    path = Path(path)
    fig.savefig(path, dpi=_DPI, format='png')
    return path


def _scale_to(signal, amplitude):
    """Return ``signal`` scaled so that its peak magnitude equals ``amplitude``."""
    peak = float(np.max(np.abs(signal)))
    return signal * (amplitude / peak) if peak > 0.0 else signal


def _draw_scaled_reference(ax, t, reference, acceleration, amplitude, label=False):
    """Draw r and a(r), both scaled to ``amplitude``, in grey behind the data."""
    ax.plot(t, _scale_to(reference, amplitude), linestyle='--', zorder=0,
            label='reference r (scaled)' if label else None, **_REFERENCE_STYLE)
    ax.plot(t, _scale_to(acceleration, amplitude), linestyle=':', zorder=0,
            label='acceleration a(r) (scaled)' if label else None, **_REFERENCE_STYLE)


def _peak(signals):
    """Return the largest magnitude over a list of arrays (1 if all are zero)."""
    peak = max((float(np.max(np.abs(s))) for s in signals), default=0.0)
    return peak if peak > 0.0 else 1.0


def _panel(ax, t, reference, acceleration, curves, scale, ylabel, title):
    """
    Draw one time-domain panel.

    Parameters
    ----------
    ax : matplotlib.axes.Axes
        Target axes.
    t, reference, acceleration : numpy.ndarray
        Time [s], reference [m] and its acceleration [m/s^2], scaled into the panel.
    curves : list of tuple
        ``(label, colour, signal)`` in SI units.
    scale : float
        Factor from SI to the plotted unit (e.g. 1e6 for micrometres).
    ylabel, title : str
        Axis label with the unit, and the panel title.

    """
    amplitude = _peak([s for _, _, s in curves]) * scale
    _draw_scaled_reference(ax, t, reference, acceleration, amplitude, label=True)
    for label, colour, signal in curves:
        ax.plot(t, signal * scale, color=colour, linewidth=0.9, label=label)
    ax.set_ylabel(ylabel)
    ax.set_title(title, loc='left', fontsize=9)
    ax.grid(True, alpha=0.3)


def fig4_error_feedforward(path, time, reference, acceleration, methods, zoom_ratio=0.2):
    """
    Plot the error and feedforward per method over the training task (paper Fig. 4).

    Four panels over time: the tracking error of every method [um]; a zoom [nm] on
    the methods whose peak error is below ``zoom_ratio`` times the largest; the
    feedforward [A]; and each feedforward minus the first method's [A].

    Parameters
    ----------
    path : str or pathlib.Path
        Output PNG.
    time : numpy.ndarray
        Sample times [s], shape ``(N,)``.
    reference : numpy.ndarray
        Reference position r [m].
    acceleration : numpy.ndarray
        Reference acceleration a(r) [m/s^2].
    methods : sequence of tuple
        ``(label, e, f)``: tracking error [m] and feedforward [A] of one trial per
        method, the reference method (NOILC) first.
    zoom_ratio : float
        Peak-error ratio below which a method appears in the zoom panel.

    Returns
    -------
    pathlib.Path
        The written file.

    """
    curves = [(label, _COLOURS[i % len(_COLOURS)], np.asarray(e), np.asarray(f))
              for i, (label, e, f) in enumerate(methods)]
    errors = [(label, colour, e) for label, colour, e, _ in curves]
    worst = _peak([e for _, _, e in errors])
    small = [c for c in errors if _peak([c[2]]) <= zoom_ratio * worst] or errors
    base = curves[0][3]
    fig = _new_figure(10.0, 11.0)
    axes = fig.subplots(4, 1, sharex=True)
    _panel(axes[0], time, reference, acceleration, errors, 1e6, r'error $e$ [$\mu$m]',
           '(a) tracking error on the training task (paper Fig. 4)')
    _panel(axes[1], time, reference, acceleration, small, 1e9, 'error $e$ [nm]',
           '(b) tracking error, zoom: ' + ', '.join(label for label, _, _ in small))
    _panel(axes[2], time, reference, acceleration,
           [(label, colour, f) for label, colour, _, f in curves], 1.0, 'feedforward $f$ [A]',
           '(c) feedforward')
    _panel(axes[3], time, reference, acceleration,
           [(label, colour, f - base) for label, colour, _, f in curves[1:]], 1.0,
           'difference of $f$ [A]',
           f'(d) feedforward minus that of {curves[0][0]}')
    axes[3].set_xlabel('time $t$ [s]')
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc='outside upper center', ncol=3, fontsize=9)
    return _save(fig, path)


def fig5_saturation(path, phi, i_max, peak_current, span=3.0, points=400):
    """
    Plot the identified and true current-force relations (paper Fig. 5).

    Currents and forces are normalised to the maximum NOILC current: the abscissa is
    ``u / max|f_NOILC|``, the ordinate ``g(u) / max|f_NOILC|``, i.e. the force over
    ``Kf max|f_NOILC|``, so the linear relation is the diagonal.

    Parameters
    ----------
    path : str or pathlib.Path
        Output PNG.
    phi : float or None
        Identified saturation parameter [A] (None or inf: linear fit won).
    i_max : float
        True saturation parameter of the simulated plant [A].
    peak_current : float
        ``max |f_NOILC|`` [A].
    span : float
        Largest normalised current shown.
    points : int
        Number of curve points.

    Returns
    -------
    pathlib.Path
        The written file.

    """
    u = np.linspace(0.0, span, points)
    fig = _new_figure(6.5, 5.0)
    ax = fig.subplots()
    ax.axvspan(0.0, 1.0, color='0.9', zorder=0, label=r'current range of $f_{NOILC}$')
    ax.plot(u, u, color=_COLOURS[1], label='linear (pre-existing)')
    if phi is not None and math.isfinite(phi):
        rel = phi / peak_current
        ax.plot(u, rel * np.tanh(u / rel), color=_COLOURS[2], linewidth=2.0,
                label=rf'identified: $\varphi$ = {rel:.3f} $\max|f_{{NOILC}}|$ = {phi:.3f} A')
    rel_true = i_max / peak_current
    ax.plot(u, rel_true * np.tanh(u / rel_true), color='k', linestyle=':', linewidth=2.0,
            label=rf'true: $i_{{max}}$ = {rel_true:.3f} $\max|f_{{NOILC}}|$ = {i_max:.3f} A')
    ax.set_xlim(0.0, span)
    ax.set_ylim(0.0, span)
    ax.set_xlabel(r'current $u\,/\,\max|f_{NOILC}|$ [-]')
    ax.set_ylabel(r'force $/\,(K_f\,\max|f_{NOILC}|) = g(u)\,/\,\max|f_{NOILC}|$ [-]')
    ax.set_title('Current-force relation, magnetic saturation (paper Fig. 5)')
    ax.grid(True, alpha=0.3)
    ax.legend(loc='upper left', fontsize=8)
    return _save(fig, path)


def fig5b_models(path, models, best, truth, peak_current, span=3.0, points=400):
    """
    Plot the identified relation of every model against the true saturation (Fig. 5b).

    Parameters
    ----------
    path : str or pathlib.Path
        Output PNG.
    models : dict
        results.json ``models`` (``nonlinearity``, ``parameters``).
    best : str
        Name of the chosen model (drawn bold).
    truth : callable
        The simulated ``g(u)`` [A] for an array of currents [A].
    peak_current : float
        ``max |f_NOILC|`` [A].
    span : float
        Largest normalised current shown.
    points : int
        Number of curve points.

    Returns
    -------
    pathlib.Path
        The written file.

    """
    fig = _new_figure(6.5, 5.0)
    ax = fig.subplots()
    ax.axvspan(0.0, 1.0, color='0.92', zorder=0, label=r'current range of $f_{NOILC}$')
    u = np.linspace(0.0, span, points) * peak_current
    ax.plot(u / peak_current, truth(u) / peak_current, color='k', linestyle=':',
            linewidth=2.5, label='simulated truth g(u)', zorder=5)
    for i, (name, entry) in enumerate(models.items()):
        params = {k: v for k, v in entry['parameters'].items() if k != 'theta'}
        h = make_nonlinearity(entry['nonlinearity'], params)
        x = np.linspace(0.0, span, points) * peak_current
        hx, slope, _, _ = h.derivatives(x)
        keep = slope > 0.0  # beyond the domain guard h is constant: not part of the curve
        ax.plot(hx[keep] / peak_current, x[keep] / peak_current,
                color=f'C{i % 10}', linewidth=2.5 if name == best else 1.2,
                label=f'{name} ({entry["nonlinearity"]})' + (' - best' if name == best else ''))
    ax.set_xlim(0.0, span)
    ax.set_ylim(0.0, span)
    ax.set_xlabel(r'current $u\,/\,\max|f_{NOILC}|$ [-]')
    ax.set_ylabel(r'force-producing current $x = h^{-1}(u)\,/\,\max|f_{NOILC}|$ [-]')
    ax.set_title('Identified current-force relation per model (Fig. 5 generalised)')
    ax.grid(True, alpha=0.3)
    ax.legend(loc='upper left', fontsize=7)
    return _save(fig, path)


def _valley(theta2, cost):
    """Return the minimising theta2 for each phi, refined by a parabola through 3 points."""
    theta2 = np.asarray(theta2, dtype=float)
    out = np.empty(cost.shape[0])
    for i, row in enumerate(cost):
        k = int(np.clip(np.argmin(row), 1, len(row) - 2))
        c0, c1, c2 = row[k - 1:k + 2]
        curvature = c0 - 2.0 * c1 + c2
        shift = 0.5 * (c0 - c2) / curvature if curvature > 0.0 else 0.0
        step = theta2[k + 1] - theta2[k]
        out[i] = theta2[k] + float(np.clip(shift, -1.0, 1.0)) * step
    return out


def _plain_log_axis(axis, values):
    """Label a log axis with plain numbers from 1-2-5-like steps within the data range."""
    lo, hi = float(np.min(values)), float(np.max(values))
    ticks = [t for t in (0.2, 0.3, 0.5, 0.7, 1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 7.0, 10.0, 15.0,
                         20.0, 30.0, 50.0) if lo <= t <= hi]
    axis.set_major_locator(FixedLocator(ticks))
    axis.set_major_formatter(ScalarFormatter())
    axis.set_minor_formatter(NullFormatter())


def fig6_landscape(path, phi, theta2, cost, optimum, peak_current, theta2_scale, cost_scale,
                   levels=30):
    """
    Contour the control-relevant cost over (phi, theta2) at fixed theta1 (paper Fig. 6).

    Parameters
    ----------
    path : str or pathlib.Path
        Output PNG.
    phi : numpy.ndarray
        Saturation parameters of the grid [A], shape ``(n_phi,)``.
    theta2 : numpy.ndarray
        Mass parameters of the grid [A s^2/m], shape ``(n_theta2,)``.
    cost : numpy.ndarray
        K [m^2], shape ``(n_phi, n_theta2)``.
    optimum : tuple of float
        ``(phi, theta2)`` of the fit [A, A s^2/m].
    peak_current : float
        ``max |f_NOILC|`` [A]; phi is shown relative to it.
    theta2_scale : float
        theta2 is shown relative to this value [A s^2/m] (the linear fit's).
    cost_scale : float
        The cost is shown relative to this value [m^2] (``||SP_hat f_NOILC||^2``).
    levels : int
        Number of contour levels.

    Returns
    -------
    pathlib.Path
        The written file.

    """
    x = np.asarray(phi, dtype=float) / peak_current
    y = np.asarray(theta2, dtype=float) / theta2_scale
    cost = np.asarray(cost, dtype=float)
    z = np.log10(np.maximum(cost / cost_scale, 1e-300))
    fig = _new_figure(7.0, 5.5)
    ax = fig.subplots()
    grid_x, grid_y = np.meshgrid(x, y, indexing='ij')
    filled = ax.contourf(grid_x, grid_y, z, levels=levels, cmap='viridis')
    ax.contour(grid_x, grid_y, z, levels=levels, colors='k', linewidths=0.3, alpha=0.5)
    fig.colorbar(filled, ax=ax,
                 label=r'$\log_{10}\,(K\,/\,\|\widehat{SP} f_{NOILC}\|^2)$ [-]')
    ax.plot(x, _valley(y, cost), color='w', linestyle='--', linewidth=1.2,
            label=r'valley: best $\theta_2$ for each $\varphi$')
    if optimum[0] is not None and math.isfinite(optimum[0]):
        ax.plot(optimum[0] / peak_current, optimum[1] / theta2_scale, 'x', color='r',
                markersize=13, markeredgewidth=3,
                label=f'optimum ({optimum[0] / peak_current:.3f}, '
                      f'{optimum[1] / theta2_scale:.4f})')
    ax.set_xscale('log')
    _plain_log_axis(ax.xaxis, x)
    ax.set_xlabel(r'saturation parameter $\varphi\,/\,\max|f_{NOILC}|$ [-]')
    ax.set_ylabel(r'mass parameter $\theta_2\,/\,\theta_2$ of the linear fit [-]')
    ax.set_title(r'Control-relevant cost at the optimal $\theta_1$ (paper Fig. 6)')
    ax.legend(loc='upper right', fontsize=8)
    return _save(fig, path)


def _panels_of(references):
    """
    Split references into a varying-distance and a varying-acceleration group.

    A reference belongs to the distance group if its peak acceleration is the most
    common one, and to the acceleration group if its distance is the most common
    one (the common reference is in both); a reference in neither is in both.
    """
    common_a = Counter(r['acceleration'] for r in references).most_common(1)[0][0]
    common_d = Counter(r['distance'] for r in references).most_common(1)[0][0]
    rest = [r for r in references
            if r['acceleration'] != common_a and r['distance'] != common_d]
    by_distance = [r for r in references if r['acceleration'] == common_a] + rest
    by_acceleration = [r for r in references if r['distance'] == common_d] + rest
    return by_distance, by_acceleration


def _panel_title(refs, varying, fixed, unit, template):
    """Return 'varying X', with the fixed quantity when all references share it."""
    values = {r[fixed] for r in refs}
    if len(values) != 1:
        return f'varying {varying}'
    return f'varying {varying} (' + template.format(values.pop() * unit) + ')'


def fig7_theta2(path, references, spreads=None, theta2_true=None):
    """
    Plot theta2 per reference for both methods (paper Fig. 7).

    Parameters
    ----------
    path : str or pathlib.Path
        Output PNG.
    references : list of dict
        ``distance`` [m], ``acceleration`` [m/s^2], ``theta2_linear`` and
        ``theta2_wiener`` [A s^2/m] per reference.
    spreads : dict, optional
        ``{'linear': s, 'wiener': s}``, (max - min) / mean over all references [-],
        shown in the legend.
    theta2_true : float, optional
        True m / Kf [A s^2/m], drawn as a line.

    Returns
    -------
    pathlib.Path
        The written file.

    """
    scale = references[0]['theta2_linear']
    spreads = spreads or {}
    by_d, by_a = _panels_of(references)
    fig = _new_figure(11.0, 4.8)
    axes = fig.subplots(1, 2, sharey=True)
    panels = ((axes[0], by_d, 'distance', 1e3, 'distance D [mm]',
               _panel_title(by_d, 'distance', 'acceleration', 1.0,
                            'peak acceleration {:g} m/s$^2$')),
              (axes[1], by_a, 'acceleration', 1.0, 'peak acceleration [m/s$^2$]',
               _panel_title(by_a, 'peak acceleration', 'distance', 1e3, 'distance {:g} mm')))
    for ax, refs, key, unit, xlabel, title in panels:
        xs = [r[key] * unit for r in refs]
        for mode, marker, colour, name in (('linear', '+', _COLOURS[1], 'pre-existing (linear)'),
                                           ('wiener', 'x', _COLOURS[2], 'developed (Wiener)')):
            spread = spreads.get(mode)
            label = name if spread is None else f'{name}, spread {100 * spread:.3g} %'
            ax.plot(xs, [r[f'theta2_{mode}'] / scale for r in refs], marker, color=colour,
                    markersize=11, markeredgewidth=2, linestyle='none', label=label)
        if theta2_true is not None:
            ax.axhline(theta2_true / scale, color='k', linestyle=':', linewidth=1.0,
                       label=r'true $m/K_f$')
        ax.set_xlabel(xlabel)
        ax.set_title(title, fontsize=10)
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel(r'mass parameter $\theta_2\,/\,$first pre-existing $\theta_2$ [-]')
    axes[0].legend(loc='best', fontsize=8)
    fig.suptitle('Mass parameter relearned by ILC-BF per reference (paper Fig. 7)')
    return _save(fig, path)


def make_figures(results, signals, output_dir):
    """
    Write the four figures of a reproduce run.

    Parameters
    ----------
    results : dict
        Results of :func:`wirebonder_ff.reproduce.run_experiment`.
    signals : dict
        Its ``signals``: ``time`` [s], ``reference`` [m], ``acceleration`` [m/s^2] and
        ``e_<method>`` [m], ``f_<method>`` [A] for ``noilc``, ``linear``, ``wiener``.
    output_dir : str or pathlib.Path
        Directory of the PNG files.

    Returns
    -------
    dict
        ``{key: path}`` for the keys of :data:`FIGURES`.

    """
    out = Path(output_dir)
    wiener, landscape = results['wiener_fit'], results['landscape']
    peak = landscape['peak_feedforward']
    flex = results['task_flexibility']
    trials = len(results['noilc']['rms_error'])
    labels = {'noilc': f'NOILC (trial {trials})', 'linear': 'pre-existing: linear fit',
              'wiener': 'developed: Wiener fit'}
    methods = [(labels[m], signals[f'e_{m}'], signals[f'f_{m}']) for m in labels]
    figures = {
        'fig4': fig4_error_feedforward(out / FIGURES['fig4'][0], signals['time'],
                                       signals['reference'], signals['acceleration'],
                                       methods),
        'fig5': fig5_saturation(out / FIGURES['fig5'][0], wiener['phi'],
                                results['plant']['i_max'], peak),
        'fig6': fig6_landscape(out / FIGURES['fig6'][0], landscape['phi'],
                               landscape['theta2'], landscape['cost'],
                               (landscape['phi_opt'], landscape['theta2_opt']), peak,
                               results['linear_fit']['theta'][1], landscape['cost_scale']),
        'fig7': fig7_theta2(out / FIGURES['fig7'][0], flex['references'],
                            {'linear': flex['spread_linear'], 'wiener': flex['spread_wiener']},
                            results['truth']['theta2']),
    }
    if results.get('models'):
        figures['fig5b'] = fig5b_models(out / FIGURES['fig5b'][0], results['models'],
                                        results['best_model'], _true_saturation(results),
                                        peak)
    return figures


def _true_saturation(results):
    """Return the simulated g(u) of results.json ``plant`` (for Fig. 5b only)."""
    p = results['plant']
    shape = p.get('saturation.shape', 'tanh')
    table = (p['saturation.table_current'], p['saturation.table_force']) \
        if shape == 'table' else ((), ())
    return Saturation(shape, p['i_max'], *table)
