"""
The choice of the feedforward model class by cross-validation over the moves.

:func:`choose_model` fits every candidate of
:mod:`wirebonder_ff.core.feedforward_models` on all the data and on the data
without each fold (one move of the training task, :func:`move_windows`), and
chooses by the held-out control-relevant cost with a tie rule for the number of
parameters (:data:`TIE_TOLERANCE`); see its docstring for why. The result is a
:class:`ModelChoice`.
"""

from dataclasses import dataclass, replace
import math

import numpy as np
from scipy.stats import t as student_t

from .bases import DEFAULT_BASES, feedforward_basis, RIPPLE_BASES
from .feedforward_models import (_peak_of, DEFAULT_CANDIDATES, fit_model, parse_candidate,
                                 predicted_error)
from .wiener import _validate_fit_data, DOMAIN_MARGIN

__all__ = ['TIE_TOLERANCE', 'SIGNIFICANCE', 'NOISE_TIE', 'ADEQUACY', 'move_windows',
           'ModelChoice', 'choose_model', 'significance']


#: Relative tie of the cross-validated cost within which fewer parameters win.
TIE_TOLERANCE = 0.05

#: Two-sided level of the jackknife t test of every basis beyond the paper's.
SIGNIFICANCE = 0.95

#: A simulated inverse is admissible only when its held-out misfit (simulated minus
#: measured error) has an rms within this factor of NOILC's best rms: its model explains
#: the trial to the noise. Measured: 1.00-1.04 x the noise floor on the friction plants,
#: 436-483 x on the combined ones (no ripple, mode or lag in the model); a 3 % friction
#: plant with a 2 % ripple chose it without the test (143 x the floor on the new tasks).
ADEQUACY = 2.0

#: Absolute tie: held-out costs within this fraction of the mean square NOILC error per
#: sample of the lowest one tie (an excess error below the noise is no reason for a
#: parameter).
NOISE_TIE = 0.25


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
                 tie=TIE_TOLERANCE, margin=DOMAIN_MARGIN, progress=None,
                 level=SIGNIFICANCE, noise_rms=None, closed_loop=None,
                 simulated_reason=''):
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
    own (``cv_extrapolation``). Only candidates whose every basis beyond the
    paper's (velocity, acceleration) is significant enter the choice: a
    jackknife t test over the folds' gains (:func:`significance`), so a basis
    the data do not need (a ``coulomb`` gain of 1e-5 A on a friction-free
    stage that lowers the cost by fitting the nominal model's error) cannot
    win. The winner is the admissible candidate with the fewest
    parameters among those within ``(1 + tie)`` of the lowest ``cv_relative``
    or within ``noise_rms`` (below; plus ``1e-12`` absolute, for noise-free
    data), the lowest cost breaking ties of equal size.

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
    level : float
        Two-sided level of the significance test of the added bases.
    noise_rms : float, optional
        The smallest rms error NOILC reached on the training task [m] (from the
        trials): held-out costs within ``NOISE_TIE * noise_rms^2 * N`` of the
        lowest tie as well, since f_NOILC carries the noise of its trials and
        a model that predicts it better by less than the noise does not
        track better.
    closed_loop : wirebonder_ff.core.closed_loop_model.ClosedLoopModel, optional
        The trials' loop: a ``simulated`` candidate is fitted and held out
        through its output error (the error its closed loop predicts for the
        held-out move, in place of ``SP_hat (f_NOILC - f)`` there, which
        misjudges what friction does within a sample; see
        :mod:`~wirebonder_ff.core.closed_loop_model`). Without it such
        candidates are left out (said in ``criterion``). A simulated candidate
        is admissible only when the models of rows choose Coulomb friction and
        its held-out misfit rms (``cv['misfit_rms']``) is within
        :data:`ADEQUACY` x ``noise_rms`` (``cv['adequate']``).
    simulated_reason : str
        Why there is no closed-loop model, for ``criterion``.

    Returns
    -------
    ModelChoice

    """
    f_target, r = _validate_fit_data(sp, f_target, r)
    specs = [parse_candidate(c) if isinstance(c, str) else c for c in candidates]
    if not specs:
        raise ValueError('fit.candidates must not be empty')
    if all(s.simulated for s in specs):
        raise ValueError('fit.candidates needs a model of rows besides the simulated inverses')
    left_out = [s.name for s in specs if s.simulated and closed_loop is None]
    specs = [s for s in specs if s.name not in left_out]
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
    slack = 0.0 if noise_rms is None else NOISE_TIE * float(noise_rms) ** 2 * r.size / energy
    fits = {}
    not_fitted = []
    rows = [spec for spec in specs if not spec.simulated]
    simulated = [spec for spec in specs if spec.simulated]
    for spec in rows + simulated:
        if spec.simulated:
            best_rows = _best(fits, tie, slack)  # fits holds the rows only so far
            if 'coulomb' not in fits[best_rows].spec.bases or \
                    not _supported(spec, fits.values()) or \
                    _explained(spec, fits.values(), noise_rms):
                not_fitted.append(spec.name)
                continue
        fit = fit_model(sp, f_target, r, spec, margin=margin, closed_loop=closed_loop)
        if spec.simulated and noise_rms is not None:
            misfit = math.sqrt(fit.cost / r.size)
            if not _adequate(misfit, noise_rms):
                # Not even the trial it was fitted to does the model explain: no folds (each
                # would spend its evaluations in vain), not admissible.
                fit.cv = {'cost': float(fit.cost), 'relative': float(fit.cost) / energy,
                          'fold_costs': [], 'extrapolation_fold': extrapolation,
                          'extrapolation_relative': None, 'theta_spread': [],
                          'theta_t': [], 't_critical': None, 'significant': False,
                          'misfit_rms': misfit, 'adequate': False,
                          'folds': 'skipped: the in-sample misfit is beyond the adequacy'}
                fits[spec.name] = fit
                if progress is not None:
                    progress(spec.name, fit)
                continue
        # The folds refit theta and h with the basis scales estimated on all the data
        # (the Coulomb smoothing, the ripple period, the lag): one search per model, not
        # per fold.
        fixed = replace(spec, coulomb_velocity=fit.coulomb_velocity,
                        ripple_period=fit.ripple_period,
                        current_lag=None if spec.current_lag is None or fit.current_lag == 0.0
                        else fit.current_lag)
        held = []
        fold_theta = []
        for a, b in folds:
            w = np.ones(r.size)
            w[a:b] = 0.0
            part = fit_model(sp, f_target, r, fixed, weights=w, margin=margin,
                             closed_loop=closed_loop, start=fit if spec.simulated else None)
            res = predicted_error(part, sp, f_target, r, closed_loop, margin)[a:b]
            held.append(float(res @ res))
            fold_theta.append(part.theta.tolist())
        fold_theta = np.array(fold_theta)
        mean = np.mean(fold_theta, axis=0)
        spread = [float((np.max(c) - np.min(c)) / abs(m)) if m else math.inf
                  for c, m in zip(fold_theta.T, mean)]
        fit.cv = {'cost': float(sum(held)), 'relative': float(sum(held)) / energy,
                  'fold_costs': held, 'extrapolation_fold': extrapolation,
                  'extrapolation_relative': held[extrapolation] / energy,
                  'theta_spread': spread,
                  **significance(fit.theta, fold_theta, spec.bases, level)}
        if spec.simulated:
            held_samples = sum(b - a for a, b in folds)
            misfit = math.sqrt(float(sum(held)) / held_samples)
            fit.cv['misfit_rms'] = misfit
            fit.cv['adequate'] = _adequate(misfit, noise_rms)
        fits[spec.name] = fit
        if progress is not None:
            progress(spec.name, fit)
    best = _best(fits, tie, slack)
    criterion = (f'leave-one-move-out cross-validated control-relevant cost over {len(folds)} '
                 f'moves among the models whose added bases are significant (jackknife over '
                 f'the moves, two-sided {100.0 * level:g} %); fewest parameters within '
                 f'{100.0 * tie:g} % of the lowest')
    if noise_rms is not None:
        criterion += (f' or within {NOISE_TIE:g} x the mean square NOILC error '
                      f'({float(noise_rms):.3g} m rms) of it')
    if simulated:
        criterion += ('; a simulated inverse (its cost the output error of its closed loop) '
                      'only when the models of rows choose Coulomb friction, its held-out '
                      f'misfit within {ADEQUACY:g} x the NOILC rms, and then by the same rule')
    if not_fitted:
        criterion += (f'; not fitted (no Coulomb friction chosen, a lag, mode or ripple no '
                      f'significant model of rows has, or a simulated model of fewer bases '
                      f'explains the trial to the noise): {", ".join(not_fitted)}')
    if left_out:
        why = simulated_reason or 'no closed-loop model for their output error'
        criterion += f'; left out ({why}): {", ".join(left_out)}'
    return ModelChoice(fits=fits, best=best, folds=folds, tie=float(tie), criterion=criterion)


def _supported(spec, row_fits):
    """
    Whether the data support every basis of a simulated model beyond its rigid body.

    Its lag / mode (``jerk``, ``snap``) and ripple bases must each be in a model of rows
    whose added bases are significant: the output-error fits cost a simulated trial per
    evaluation, and a lag or ripple the rows find nothing of is not fitted.
    """
    found = set()
    for fit in row_fits:
        if fit.cv.get('significant'):
            found.update(fit.spec.bases)
    return all(b in found for b in spec.bases if b not in _RIGID)


def _explained(spec, fits, noise_rms):
    """
    Whether a simulated model of fewer bases already explains the trial to the noise.

    A model nested in ``spec`` (its bases a proper subset, the same saturation) whose
    held-out misfit is within :data:`ADEQUACY`: ``spec`` could only fit the noise
    better, and its output-error fits would cost a simulated trial per evaluation.
    Without a noise estimate nothing counts as explained.
    """
    if noise_rms is None:
        return False
    return any(f.spec.simulated and f.cv.get('adequate') and
               set(f.spec.bases) < set(spec.bases) and
               f.spec.nonlinearity == spec.nonlinearity for f in fits)


#: The bases of a simulated inverse's rigid body with friction (see :func:`_supported`).
_RIGID = ('velocity', 'acceleration', 'coulomb')


def _adequate(misfit_rms, noise_rms):
    """Whether a simulated model's misfit rms is within :data:`ADEQUACY` x the NOILC rms."""
    return noise_rms is None or misfit_rms <= ADEQUACY * float(noise_rms)


def _best(fits, tie, slack=0.0):
    """
    Fewest parameters within the tie of the lowest cv among the significant fits.

    The simulated inverses compete only when the models of rows alone choose
    one with Coulomb friction: their cost (output error) is not the same
    measure as ``SP_hat (f_NOILC - f)``, lower on any stage, so on its own it
    would pick them on a stage without friction for a friction gain of 1e-7 A.
    """
    rows = {k: f for k, f in fits.items() if not f.spec.simulated}
    if len(rows) < len(fits):
        best_rows = _best(rows, tie, slack) if rows else None
        if best_rows is None or 'coulomb' not in fits[best_rows].spec.bases:
            return best_rows if best_rows is not None else next(iter(fits))
    admissible = {k: f for k, f in fits.items()
                  if f.cv['significant'] and f.cv.get('adequate', True)} or fits
    best_cv = min(f.cv['relative'] for f in admissible.values())
    bound = max((1.0 + tie) * best_cv, best_cv + slack) + 1e-12
    tied = [k for k, f in admissible.items() if f.cv['relative'] <= bound]
    return min(tied, key=lambda k: (fits[k].n_parameters, fits[k].cv['relative']))


def significance(theta, fold_theta, bases, level=SIGNIFICANCE):
    """
    Jackknife t statistics of the gains of the bases the paper's model lacks.

    The leave-one-move-out estimates ``theta_(i)`` of K folds give the
    delete-one jackknife standard deviation ``sqrt((K - 1) / K sum_i (theta_(i)
    - mean)^2)`` of each gain; ``t = |theta| / std`` is compared with the
    Student quantile ``t_(K-1)`` of the two-sided ``level``. The moves, not the
    samples, are the independent units, so the test holds for the coloured
    residual where an F test over samples would not.

    Parameters
    ----------
    theta : numpy.ndarray
        The gains fitted on all the data, one per basis.
    fold_theta : numpy.ndarray
        The gains of each fold, shape ``(K, len(bases))``, K >= 2.
    bases : sequence of str
        Basis names.
    level : float
        Two-sided confidence level in (0, 1).

    Returns
    -------
    dict
        ``theta_t`` (one t per basis, None for velocity and acceleration),
        ``t_critical`` and ``significant`` (every added basis's ``t >=
        t_critical``, the ripple pair's larger one, the pair being one amplitude
        and phase; True without added bases).

    """
    fold_theta = np.asarray(fold_theta, dtype=float)
    k = fold_theta.shape[0]
    std = np.sqrt((k - 1) / k * np.sum((fold_theta - fold_theta.mean(axis=0)) ** 2, axis=0))
    critical = float(student_t.ppf(0.5 + 0.5 * level, k - 1))
    tvals = []
    for name, value, s in zip(bases, np.asarray(theta, dtype=float), std):
        if name in DEFAULT_BASES:
            tvals.append(None)
        else:
            # A gain at zero in every fold (a bound of the model, e.g. no friction) is not
            # significant, however small its spread.
            tvals.append(float(abs(value) / s) if s > 0.0 else
                         (math.inf if value != 0.0 else 0.0))
    # The ripple pair is one amplitude and phase: it is significant when one of them is.
    groups = [[t] for name, t in zip(bases, tvals) if t is not None and
              name not in RIPPLE_BASES]
    pair = [t for name, t in zip(bases, tvals) if name in RIPPLE_BASES]
    if pair:
        groups.append(pair)
    return {'theta_t': tvals, 't_critical': critical,
            'significant': all(max(g) >= critical for g in groups)}
