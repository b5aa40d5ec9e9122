"""
The per-reference studies of ``reproduce``: task flexibility and the feedforward models.

:func:`task_flexibility` is the paper's Fig. 7 study (ILC-BF per single-move
reference, linear and Wiener). :func:`model_study` evaluates every model of the
learner's ``fit.candidates`` fit (:mod:`wirebonder_ff.core.feedforward_models`)
on references not used for fitting: its extrapolation rms (one trial per
``extrapolation.*`` reference with the model's fitted feedforward, after
:data:`RUN_IN_TRIALS` unmeasured ones with the same feedforward,
:func:`measured_trial`) and the
spread of its mass parameter (the theta of the ``acceleration`` basis) relearned
by ILC-BF, the model's nonlinearity fixed, per ``flexibility.*`` reference.
ILC-BF per reference costs ``ilc_bf.trials`` trials per reference and model, so
with ``models.ilc_bf: chosen`` (default) it runs for the best model, the
paper's and the linear one only; ``all`` runs it for every model. Everything
here is measured from trials; the truth is not read.
"""

import math

import numpy as np

from .core.model_specs import model_spec, restore_models
from .core.reference import TaskSpec

__all__ = ['ratio', 'spread', 'single_move', 'references', 'task_flexibility',
           'model_study', 'measured_trial', 'same_feedforward', 'MODEL_ILC_BF',
           'RUN_IN_TRIALS']

#: Values of the reproduce parameter ``models.ilc_bf``.
MODEL_ILC_BF = ('chosen', 'all')

#: Unmeasured trials with a feedforward before its measured extrapolation trial. A trial
#: starts from the state the last one left (in lockstep and offline no time passes between
#: trials): after another model's poor trial a Coulomb-friction stage is still creeping
#: back at the start (27 um = 1200 x the noise floor at 5 % friction, the PID integrator
#: against a damping of F_c / v_s at rest), which the next trial's error inherits (420 x
#: the floor rms for a feedforward at 6 x); the trial after that is still at 11-17 x. Two
#: run-in trials measure every feedforward from its own repeated state, as a machine
#: repeating the task sees it.
RUN_IN_TRIALS = 2


def _silent(*_args, **_kwargs):
    """Discard a progress message."""


def ratio(num, den):
    """Return ``num / den``, or None when either is missing or the ratio is not finite."""
    if num is None or den is None or den == 0.0:
        return None
    value = num / den
    return float(value) if math.isfinite(value) else None


def spread(values):
    """Return ``(max - min) / mean`` of a list of values [-]."""
    values = np.asarray(values, dtype=float)
    return ratio(float(np.ptp(values)), float(np.mean(values)))


def single_move(task, distance, acceleration):
    """Return a one-move task with the dwell, lead and settle of ``task``."""
    return TaskSpec(distances=(distance,), accelerations=(acceleration,), dwell=task.dwell,
                    lead=task.lead, settle=task.settle)


def references(config, prefix):
    """Return the ``(distance, acceleration)`` pairs of a ``reproduce`` study."""
    params = config['reproduce']
    return list(zip(params[prefix + 'distances'], params[prefix + 'accelerations']))


def task_flexibility(config, driver, progress):
    """ILC-BF per single-move reference, linear then Wiener (paper Fig. 7)."""
    trials = config['ilc_learner']['ilc_bf.trials']
    refs = []
    for i, (d, a) in enumerate(references(config, 'flexibility.')):
        progress(f'  reference {i + 1}: distance {d * 1e3:g} mm, peak acceleration {a:g} m/s^2')
        driver.set_task(single_move(config.task, d, a))
        entry = {'distance': d, 'acceleration': a}
        for mode in ('linear', 'wiener'):
            result = driver.ilc_bf(mode, trials)
            entry.update({f'theta2_{mode}': result['theta'][1], f'theta_{mode}': result['theta'],
                          f'rms_{mode}': result['rms_error'][-1]})
        refs.append(entry)
    spreads = {mode: spread([r[f'theta2_{mode}'] for r in refs])
               for mode in ('linear', 'wiener')}
    return {'references': refs, 'spread_linear': spreads['linear'],
            'spread_wiener': spreads['wiener'],
            'ratio': ratio(spreads['linear'], spreads['wiener'])}


def measured_trial(driver, spec, run_in=RUN_IN_TRIALS):
    """
    Run a feedforward ``run_in`` times unmeasured, then once more; return the last record.

    Parameters
    ----------
    driver : object
        The reproduce driver (``trial(spec)``), its task set.
    spec : wirebonder_ff.core.feedforward.FeedforwardSpec
        The feedforward.
    run_in : int
        Unmeasured trials first (:data:`RUN_IN_TRIALS`), >= 0.

    Returns
    -------
    wirebonder_ff.core.trials.TrialRecord
        The measured trial, or the first aborted one.

    """
    for _ in range(int(run_in)):
        rec = driver.trial(spec)
        if rec.meta.get('aborted'):
            return rec
    return driver.trial(spec)


def same_feedforward(a, b):
    """
    Tell whether two FeedforwardSpecs give the same feedforward (to 1e-9 relative).

    Same mode, bases, nonlinearity, inverse (its refinement, its lag), shape
    parameters and preview; gains and phi
    equal to 1e-9 relative (a fit stored and restored, or the paper model's fit
    and the Wiener fit, differ in the last digits).
    """
    def close(x, y):
        x, y = np.atleast_1d(np.asarray(x, dtype=float)), np.atleast_1d(np.asarray(y, float))
        return x.shape == y.shape and bool(np.allclose(x, y, rtol=1e-9, atol=0.0))

    if (a.mode, a.bases, a.preview_samples, a.inverse, a.refine_iterations) != \
            (b.mode, b.bases, b.preview_samples, b.inverse, b.refine_iterations):
        return False
    if a.mode == 'wiener' and a.nonlinearity != b.nonlinearity:
        return False
    fields = ['theta']
    if a.mode == 'wiener':
        fields += ['knots', 'log_slopes'] if a.nonlinearity == 'monotone' else ['phi']
    if 'coulomb' in a.bases:
        fields.append('coulomb_velocity')
    if 'ripple_sin' in a.bases or 'ripple_cos' in a.bases:
        fields.append('ripple_period')
    if a.inverse == 'simulated':
        fields.append('current_lag')
    return all(close(getattr(a, f), getattr(b, f)) for f in fields)


def _known(choice, name, known):
    """Return the measured entry of ``known`` for model ``name``'s feedforward, or None."""
    spec = model_spec(choice.fits[name])
    for entry in (known or {}).values():
        if same_feedforward(spec, entry['spec']):
            return entry
    return None


def _extrapolation_rms(config, driver, choice, known=None):
    """Rms error per model and extrapolation reference (None: the trial aborted)."""
    per = {name: [] for name in choice.fits}
    measured = {name: _known(choice, name, known) for name in choice.fits}
    for name, entry in measured.items():
        if entry is not None and entry.get('extrapolation') is not None:
            per[name] = list(entry['extrapolation'])
    for d, a in references(config, 'extrapolation.'):
        driver.set_task(single_move(config.task, d, a))
        for name, fit in choice.fits.items():
            if measured[name] is not None and measured[name].get('extrapolation') is not None:
                continue
            rec = measured_trial(driver, model_spec(fit))
            per[name].append(None if rec.meta.get('aborted') else float(rec.rms_error))
    return per


def _ilc_bf_models(config, choice):
    """Return the models ILC-BF runs for per reference (``models.ilc_bf``)."""
    if config['reproduce']['models.ilc_bf'] == 'all':
        return list(choice.fits)
    return list(dict.fromkeys(n for n in (choice.best, 'paper', 'linear') if n in choice.fits))


def _mass_parameters(config, driver, choice, which, progress, known=None):
    """ILC-BF per flexibility reference and model: the final theta of acceleration."""
    trials = config['ilc_learner']['ilc_bf.trials']
    per = {name: [] for name in which}
    run = []
    for name in which:
        entry = _known(choice, name, known)
        if entry is not None and entry.get('mass_parameters') is not None:
            per[name] = list(entry['mass_parameters'])
        else:
            run.append(name)
    if not run:
        return per
    for i, (d, a) in enumerate(references(config, 'flexibility.')):
        progress(f'  models, reference {i + 1}: ILC-BF of {", ".join(run)}')
        driver.set_task(single_move(config.task, d, a))
        for name in run:
            result = driver.ilc_bf('model', trials, model=name)
            bases = choice.fits[name].spec.bases
            per[name].append(result['theta'][bases.index('acceleration')]
                             if 'acceleration' in bases else None)
    return per


def model_study(config, driver, fits, noise_floor, progress=_silent, known=None):
    """
    Extrapolation rms and mass-parameter spread of every fitted model.

    Parameters
    ----------
    config : wirebonder_ff.core.config.Config
        The configuration (``reproduce`` references, ``ilc_bf.trials``).
    driver : object
        The reproduce driver (``trial``, ``set_task``, ``ilc_bf(mode, trials, model=)``).
    fits : dict
        The driver's ``fit()``; its ``models`` is ``ModelChoice.as_results()``.
    noise_floor : float
        Rms of the noise-induced error [m].
    progress : callable
        ``progress(message)``.
    known : dict, optional
        Feedforwards already measured on the same references: {label: {``spec``
        (FeedforwardSpec), ``extrapolation`` (rms per extrapolation reference
        [m]), ``mass_parameters`` (the acceleration theta per flexibility
        reference from ILC-BF)}}. A model whose feedforward is the same
        (:func:`same_feedforward`: the paper model's fit is the Wiener fit, the
        linear model's the linear fit) takes these instead of running the
        trials again; its entry says so in ``measured_in``.

    Returns
    -------
    dict
        ``models`` {name: the fit entry plus ``extrapolation_rms`` (mean over the
        references [m], None if a trial aborted), ``extrapolation_references``,
        ``extrapolation_over_linear``, ``extrapolation_over_floor``, ``spread``
        (of the acceleration theta over the flexibility references [-], None
        where not measured), ``mass_parameters``}, ``best_model`` and
        ``model_choice`` (criterion, folds, ``ilc_bf_models``, and the cost of
        the best model over the paper's, cross-validated and on all data).

    """
    data = fits.get('models')
    if not data or not data.get('models'):
        return {}
    choice = restore_models(data)
    rms = _extrapolation_rms(config, driver, choice, known)
    which = _ilc_bf_models(config, choice)
    mass = _mass_parameters(config, driver, choice, which, progress, known)
    models = {}
    means = {n: (None if not v or any(x is None for x in v) else float(np.mean(v)))
             for n, v in rms.items()}
    for name, entry in data['models'].items():
        values = mass.get(name)
        measured = values is not None and all(v is not None for v in values)
        models[name] = {**entry, 'extrapolation_rms': means[name],
                        'extrapolation_references': rms[name],
                        'extrapolation_over_linear': ratio(means[name], means.get('linear')),
                        'extrapolation_over_floor': ratio(means[name], noise_floor),
                        'spread': spread(values) if measured else None,
                        'mass_parameters': values if measured else None}
        same = {label for label, k in (known or {}).items()
                if same_feedforward(model_spec(choice.fits[name]), k['spec'])}
        if same:
            models[name]['measured_in'] = sorted(same)
    summary = dict(data.get('model_choice', {}))
    summary['ilc_bf_models'] = which
    best, paper = choice.fits[choice.best], choice.fits.get('paper')
    if paper is not None:
        summary['best_over_paper_cv'] = ratio(best.cv.get('relative'), paper.cv.get('relative'))
        summary['best_over_paper_cost'] = ratio(best.cost, paper.cost)
    return {'models': models, 'best_model': choice.best, 'model_choice': summary}
