"""
The choice of the feedforward model class by cross-validation over the moves.

:func:`choose_model` fits every candidate of
:mod:`wirebonder_ff.core.feedforward_models` on all the data and on the data
without each fold (one move of the training task, :func:`move_windows`), and
chooses by the held-out control-relevant cost with a tie rule for the number of
parameters (:data:`TIE_TOLERANCE`); see its docstring for why. The result is a
:class:`ModelChoice`.
"""

from dataclasses import dataclass
import math

import numpy as np

from .bases import feedforward_basis
from .feedforward_models import _peak_of, DEFAULT_CANDIDATES, fit_model, parse_candidate
from .wiener import _validate_fit_data, DOMAIN_MARGIN

__all__ = ['TIE_TOLERANCE', 'move_windows', 'ModelChoice', 'choose_model']


#: Relative tie of the cross-validated cost within which fewer parameters win.
TIE_TOLERANCE = 0.05


def move_windows(r, rest_tolerance=1e-9):
    """
    Sample windows of the moves of a task, one per cross-validation fold.

    A segment is a run of samples where r changes (``|r_k+1 - r_k| >
    rest_tolerance * max |r|``); consecutive segments of equal length and peak
    speed (the out and back of one move of a task) form one move. Windows
    split the rests between moves at their middle and cover the whole trial.

    Parameters
    ----------
    r : numpy.ndarray
        Reference [m].
    rest_tolerance : float
        Relative step below which r is at rest.

    Returns
    -------
    list of tuple of int
        ``(start, stop)`` index ranges, in time order.

    """
    r = np.asarray(r, dtype=float)
    scale = _peak_of(r) or 1.0
    steps = np.abs(np.diff(r))
    moving = np.concatenate([steps > rest_tolerance * scale, [False]])
    edges = np.flatnonzero(np.diff(np.concatenate([[0], moving.astype(int), [0]])))
    segments = list(zip(edges[::2], edges[1::2] + 1))  # stop includes the landing sample
    moves = []
    i = 0
    while i < len(segments):
        a, b = segments[i]
        if i + 1 < len(segments):
            c, d = segments[i + 1]
            same_length = abs((b - a) - (d - c)) <= 1
            pa, pc = steps[a:b - 1].max(), steps[c:d - 1].max()
            if same_length and abs(pa - pc) <= 1e-2 * max(pa, pc):
                moves.append((a, d))
                i += 2
                continue
        moves.append((a, b))
        i += 1
    windows = []
    for j, (a, b) in enumerate(moves):
        start = 0 if j == 0 else (moves[j - 1][1] + a) // 2
        stop = r.size if j == len(moves) - 1 else (b + moves[j + 1][0]) // 2
        windows.append((int(start), int(stop)))
    return windows


@dataclass
class ModelChoice:
    """
    All candidates' fits and the chosen one.

    Attributes
    ----------
    fits : dict
        Name -> :class:`~wirebonder_ff.core.feedforward_models.ModelFit` on all the
        data, each with its ``cv``.
    best : str
        Name of the chosen model.
    folds : list of tuple of int
        The held-out windows.
    tie : float
        The tie tolerance used.
    criterion : str
        One line: how ``best`` was chosen.

    """

    fits: dict
    best: str
    folds: list
    tie: float
    criterion: str

    @property
    def best_fit(self):
        """Return the chosen :class:`~wirebonder_ff.core.feedforward_models.ModelFit`."""
        return self.fits[self.best]

    def as_results(self):
        """``{'models': {name: {...}}, 'best_model': name, 'model_choice': {...}}``."""
        return {'models': {k: v.as_dict() for k, v in self.fits.items()},
                'best_model': self.best,
                'model_choice': {'criterion': self.criterion, 'tie': self.tie,
                                 'folds': [list(f) for f in self.folds]}}


def choose_model(sp, f_target, r, candidates=DEFAULT_CANDIDATES, folds=None,
                 tie=TIE_TOLERANCE, margin=DOMAIN_MARGIN, progress=None):
    """
    Fit every candidate and choose one by cross-validation over the moves.

    Criterion: leave-one-move-out cross-validation of the control-relevant
    cost. For each fold (one move of the training task, :func:`move_windows`)
    each candidate is refitted with that move's window removed from the
    residual, and its cost ``||SP_hat (f_NOILC - f)||^2`` is evaluated on the
    window it did not see; the sum over the folds, relative to
    ``||SP_hat f_NOILC||^2``, is the candidate's ``cv_relative``. The fold of
    the fastest move (highest peak acceleration) tests extrapolation in
    amplitude, the regime where the models differ most, and is reported on its
    own (``cv_extrapolation``). The winner is the candidate with the fewest
    parameters among those within ``(1 + tie)`` of the lowest ``cv_relative``
    (plus ``1e-12`` absolute, for noise-free data), the lowest cost breaking
    ties of equal size.

    Why this and not an information criterion: the residual of the fit is a
    filtered, strongly coloured signal dominated by what the model cannot
    express, not white noise, so AIC/BIC, which count samples as independent,
    would reward any extra parameter that lowers the cost by a fraction of a
    percent. A held-out move costs what a new task would: an extra parameter
    only wins if it predicts data it was not fitted on, which is the
    extrapolation the feedforward is for. The tie rule keeps the simpler
    model when the gain is within what the choice of folds moves the cost.

    Parameters
    ----------
    sp : wirebonder_ff.core.sensitivity.ProcessSensitivity
        The model SP_hat.
    f_target : numpy.ndarray
        f_NOILC [A].
    r : numpy.ndarray
        Reference of the training task [m].
    candidates : sequence of ModelSpec or str
        The model classes (names unique).
    folds : list of tuple of int, optional
        Held-out windows ``(start, stop)``; default :func:`move_windows`. At least 2.
    tie : float
        Relative tie tolerance, >= 0.
    margin : float
        Domain guard margin.
    progress : callable, optional
        ``progress(name, fit)`` after each candidate.

    Returns
    -------
    ModelChoice

    """
    f_target, r = _validate_fit_data(sp, f_target, r)
    specs = [parse_candidate(c) if isinstance(c, str) else c for c in candidates]
    if not specs:
        raise ValueError('fit.candidates must not be empty')
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise ValueError(f'fit.candidates names {names} must be unique')
    if not (math.isfinite(tie) and tie >= 0.0):
        raise ValueError(f'tie = {tie!r} must be finite and >= 0')
    folds = move_windows(r) if folds is None else [(int(a), int(b)) for a, b in folds]
    if len(folds) < 2:
        raise ValueError(f'cross-validation needs at least 2 moves in the training task, '
                         f'found {len(folds)}')
    for a, b in folds:
        if not (0 <= a < b <= r.size):
            raise ValueError(f'fold ({a}, {b}) is not a window of the {r.size} samples')
    basis_a = feedforward_basis(r, sp.sample_time, ('acceleration',))[0]
    peak_acc = [_peak_of(basis_a[a:b]) for a, b in folds]
    extrapolation = int(np.argmax(peak_acc))
    target = sp.apply(f_target)
    energy = float(target @ target)
    fits = {}
    for spec in specs:
        fit = fit_model(sp, f_target, r, spec, margin=margin)
        held = []
        fold_theta = []
        for a, b in folds:
            w = np.ones(r.size)
            w[a:b] = 0.0
            part = fit_model(sp, f_target, r, spec, weights=w, margin=margin)
            f, _ = part.feedforward(r, sp.sample_time, margin)
            res = (target - sp.apply(f))[a:b]
            held.append(float(res @ res))
            fold_theta.append(part.theta.tolist())
        fold_theta = np.array(fold_theta)
        mean = np.mean(fold_theta, axis=0)
        spread = [float((np.max(c) - np.min(c)) / abs(m)) if m else math.inf
                  for c, m in zip(fold_theta.T, mean)]
        fit.cv = {'cost': float(sum(held)), 'relative': float(sum(held)) / energy,
                  'fold_costs': held, 'extrapolation_fold': extrapolation,
                  'extrapolation_relative': held[extrapolation] / energy,
                  'theta_spread': spread}
        fits[spec.name] = fit
        if progress is not None:
            progress(spec.name, fit)
    best_cv = min(f.cv['relative'] for f in fits.values())
    bound = (1.0 + tie) * best_cv + 1e-12
    tied = [k for k, f in fits.items() if f.cv['relative'] <= bound]
    best = min(tied, key=lambda k: (fits[k].n_parameters, fits[k].cv['relative']))
    criterion = (f'leave-one-move-out cross-validated control-relevant cost over {len(folds)} '
                 f'moves; fewest parameters within {100.0 * tie:g} % of the lowest')
    return ModelChoice(fits=fits, best=best, folds=folds, tie=float(tie), criterion=criterion)
