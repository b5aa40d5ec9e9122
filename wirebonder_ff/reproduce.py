"""
The paper's experiment end to end (paper section 4; docs/method.md, Evaluation).

``python -m wirebonder_ff.reproduce --config FILE --output DIR [--offline] [--quiet]``

Steps of :func:`run_experiment`:

1. NOILC on the training task (``ilc.trials`` trials) and the noise floor, the rms
   of the noise-induced error ``S v`` of the simulated machine;
2. the control-relevant Wiener fit and the linear fit on the last NOILC result,
   compared with the simulated truth (``phi = i_max``, ``theta2 = m / Kf``);
3. one trial each with the fitted linear and Wiener feedforward on the training
   task (paper Fig. 4);
4. the cost landscape over (phi, theta2) at the optimal theta1 (paper Fig. 6);
5. task flexibility: ILC-BF relearns theta per single-move reference, linear and
   Wiener (phi fixed), and the spread of theta2 across references (paper Fig. 7);
6. extrapolation: one trial per unseen reference with each fitted feedforward
   (after two unmeasured run-in trials with it, ``studies.RUN_IN_TRIALS``);
   then the same for every model of ``fit.candidates``, and ILC-BF per reference
   for some of them (:func:`wirebonder_ff.studies.model_study`).

It writes ``results.json``, ``signals.npz`` (the Fig. 4 signals), the four
figures of :mod:`wirebonder_ff.figures` and ``report.md`` to the output directory,
every trial as a rosbag2 in ``trials_bag/`` (:mod:`wirebonder_ff.recording`) and
the training-task fit as ``learned_params.yaml`` (:mod:`wirebonder_ff.learned_params`).

Driver protocol
---------------
:func:`run_experiment` runs trials only through a *driver*: an object with

``mode`` : str
    ``'offline'`` or ``'nodes'``, recorded in the results.
``set_task(task)``
    Select the :class:`~wirebonder_ff.core.reference.TaskSpec` of the next trials.
``noilc(trials) -> dict``
    Run ``trials`` NOILC trials on the current task from the learner's initial
    feedforward (``ilc.initial``):
    ``rms_error`` (list, m), ``records`` (TrialRecord of every trial, at least the
    first and the last), ``feedforward`` (f of the last trial, A), ``reference``
    (r, m).
``fit() -> dict``
    Control-relevant fit on the last NOILC result: ``wiener`` and ``linear``, each
    ``WienerFit.as_dict()`` plus ``grid`` (``WienerFit.grid``), and ``models``
    (``ModelChoice.as_results()`` of the ``fit.candidates`` fit).
``ilc_bf(mode, trials, model=None) -> dict``
    ILC-BF on the current task, ``mode`` ``'linear'``, ``'wiener'`` (phi fixed at
    the fit) or ``'model'`` (the fitted model ``model``, its h fixed), from the
    fitted theta: ``theta`` (final), ``thetas`` (per trial), ``rms_error`` (per
    trial, m).
``identify() -> dict`` (optional; used when ``reproduce.identify``)
    Identify the learner's nominal model from excitation trials: the keys of
    results.json ``identification`` and optionally ``bode`` (see
    :mod:`wirebonder_ff.identify_report`).
``trial(spec) -> TrialRecord``
    One trial of the current task with a
    :class:`~wirebonder_ff.core.feedforward.FeedforwardSpec`.
``close()``
    Release the machine (processes, nodes).

:class:`~wirebonder_ff.offline_driver.OfflineDriver` runs the core simulation in
this process (``--offline``); ``wirebonder_ff.node_driver.NodeSetDriver`` drives
the node set through its services and topics. Everything else
:func:`run_experiment` computes needs no trial: ``SP_hat`` from the nominal
model, the cost landscape, and the noise floor, which is a property of the
simulated machine and always computed by the
core (:func:`noise_floor_rms`).

Exit codes of :func:`main`: 0 when the experiment ran (targets met or not),
1 when it failed on the way (the message says why), 2 for bad arguments or a
bad configuration.
"""

import argparse
from collections import namedtuple
from pathlib import Path
import sys
import time

import numpy as np

from . import __version__
from .core.bases import DEFAULT_BASES, feedforward_basis
from .core.config import load_config
from .core.feedforward import FeedforwardSpec
from .core.feedforward_models import ModelFit
from .core.model_specs import model_spec
from .core.sensitivity import ProcessSensitivity
from .core.wiener import cost_landscape
from .figures import make_figures
from .identify_report import (bode_signals, identification_step, identified_model,
                              write_bode)
from .learned_params import FILE_NAME, write_spec_params
from .offline_driver import OfflineDriver
from .recording import record_driver, TrialBagWriter
from .report import target_rows, targets_table, write_report, write_results
from .studies import measured_trial, model_study, ratio as _ratio, references as _references
from .studies import RUN_IN_TRIALS
from .studies import single_move as _single_move, task_flexibility as _task_flexibility
from .truth import noise_floor_rms, plant_summary as _plant_summary
from .wallclock import mode_config, MODES, servo_counts

__all__ = ['noise_floor_rms', 'run_experiment', 'main']

#: NOILC target: rms error within FLOOR_TRIALS updates <= FLOOR_FACTOR x noise floor.
FLOOR_FACTOR = 1.5
FLOOR_TRIALS = 10
#: Every trial of the run, as a rosbag2 (MCAP) in the output (wirebonder_ff.recording).
TRIALS_BAG = 'trials_bag'
#: Landscape ranges relative to the optimum: phi (log spaced) and theta2.
LANDSCAPE_PHI = (0.5, 3.0)
LANDSCAPE_THETA2 = (0.9, 1.1)


def _silent(*_args, **_kwargs):
    """Discard a progress message."""


class DriverUnavailable(RuntimeError):
    """The requested driver cannot be created (the message says why)."""


def _relative_error(value, truth):
    """Return ``value / truth - 1``, or None when the value is missing."""
    ratio = _ratio(value, truth)
    return None if ratio is None else ratio - 1.0


def _noilc_summary(rms, floor):
    """
    Return the NOILC results: per-trial rms, noise floor and the floor figures.

    ``trials_to_floor`` is the first 0-based trial index whose rms is within
    ``FLOOR_FACTOR`` x the floor (None if none is); ``floor_ratio_after_10`` is the
    smallest rms over trial indices 0 .. ``FLOOR_TRIALS`` (the trials run with at
    most 10 updates) over the floor.
    """
    hit = next((j for j, v in enumerate(rms) if v <= FLOOR_FACTOR * floor), None)
    return {'rms_error': rms, 'noise_floor_rms': floor, 'final_rms_error': rms[-1],
            'trials_to_floor': hit,
            'floor_ratio_after_10': _ratio(min(rms[:FLOOR_TRIALS + 1]), floor)}


def _fit_summaries(fits, truth, peak):
    """Return ``wiener_fit`` and ``linear_fit`` with their errors against the truth."""
    wiener, linear = dict(fits['wiener']), dict(fits['linear'])
    wiener.update(phi_over_peak_noilc=_ratio(wiener['phi'], peak),
                  phi_error=_relative_error(wiener['phi'], truth['phi']),
                  theta2_error=_relative_error(wiener['theta'][1], truth['theta2']))
    for key in ('phi', 'clipped', 'grid'):  # meaningless for phi = inf
        linear.pop(key, None)
    linear['theta2_error'] = _relative_error(linear['theta'][1], truth['theta2'])
    return wiener, linear


def _spec_of(fit):
    """Return the FeedforwardSpec of a fit (linear when phi is missing)."""
    preview_samples = int(fit.get('preview_samples', 0))  # the drive delay it was fitted at
    if fit.get('phi') is None:
        return FeedforwardSpec('linear', theta=tuple(fit['theta']),
                               preview_samples=preview_samples)
    return FeedforwardSpec('wiener', theta=tuple(fit['theta']), phi=fit['phi'],
                           preview_samples=preview_samples)


def chosen_spec(results):
    """
    Return the FeedforwardSpec of the chosen model of a run (for ``learned_params.yaml``).

    The paper's fit (``wiener_fit``) when the best model is the paper's class or no
    model was chosen, else the best model's fit as the controller runs it.
    """
    best = results.get('best_model')
    entry = (results.get('models') or {}).get(best)
    if entry is None or (tuple(entry['bases']) == DEFAULT_BASES and
                         entry['nonlinearity'] == 'atanh'):
        return _spec_of(results['wiener_fit'])
    return model_spec(ModelFit.from_dict(best, entry))


def _checked_trial(driver, spec, run_in=0):
    """Run one trial (after ``run_in`` unmeasured ones); raise RuntimeError if aborted."""
    rec = measured_trial(driver, spec, run_in)
    if rec.meta.get('aborted'):
        raise RuntimeError(f'the {spec.mode} trial was aborted (tracking error beyond '
                           'error_limit)')
    return rec


def _training_trials(config, driver, noilc, fits):
    """
    Run the fitted feedforwards once on the training task (paper Fig. 4).

    Returns
    -------
    summary : dict
        Rms error [m] of the last NOILC trial and of the two fitted feedforwards.
    signals : dict
        ``time`` [s], ``reference`` [m], ``acceleration`` [m/s^2] and ``e_<method>``
        [m], ``f_<method>`` [A] for ``noilc``, ``linear``, ``wiener``.

    """
    driver.set_task(config.task)
    records = {'noilc': noilc['records'][-1],
               'linear': _checked_trial(driver, _spec_of(fits['linear'])),
               'wiener': _checked_trial(driver, _spec_of(fits['wiener']))}
    ts = config.plant.sample_time
    r = noilc['reference']
    signals = {'time': np.arange(r.size) * ts, 'reference': r,
               'acceleration': feedforward_basis(r, ts)[1]}
    for name, rec in records.items():
        signals[f'e_{name}'] = rec.e.copy()
        signals[f'f_{name}'] = rec.f.copy()
    summary = {f'rms_error_{name}': rec.rms_error for name, rec in records.items()}
    return summary, signals


def _landscape(config, noilc, wiener, identification=None):
    """Return the cost landscape over (phi, theta2) at the optimal theta1 (Fig. 6)."""
    sp = ProcessSensitivity.from_nominal(identified_model(config, identification),
                                         config.gains, config['controller']['servo.delay_samples'])
    f, r = noilc['feedforward'], noilc['reference']
    peak = float(np.max(np.abs(f)))
    n = config['reproduce']['landscape.points']
    phi_opt = wiener['phi']
    centre = phi_opt if phi_opt is not None else 2.0 * peak
    theta1, theta2 = wiener['theta']
    phis = centre * np.geomspace(*LANDSCAPE_PHI, n)
    theta2s = theta2 * np.linspace(*LANDSCAPE_THETA2, n)
    cost = cost_landscape(sp, f, r, theta1, phis, theta2s)
    return {'phi': phis.tolist(), 'theta2': theta2s.tolist(), 'cost': cost.tolist(),
            'theta1': theta1, 'phi_opt': phi_opt, 'theta2_opt': theta2,
            'peak_feedforward': peak, 'cost_scale': float(np.sum(sp.apply(f) ** 2))}


def _extrapolation(config, driver, fits):
    """One trial per unseen reference with each fitted feedforward."""
    specs = {'linear': _spec_of(fits['linear']),
             'wiener': _spec_of(fits['wiener'])}
    refs = []
    for d, a in _references(config, 'extrapolation.'):
        driver.set_task(_single_move(config.task, d, a))
        entry = {'distance': d, 'acceleration': a}
        entry.update({f'rms_{m}': _checked_trial(driver, s, RUN_IN_TRIALS).rms_error
                      for m, s in specs.items()})
        refs.append(entry)
    means = {m: float(np.mean([r[f'rms_{m}'] for r in refs])) for m in specs}
    return {'references': refs, 'rms_error_linear': means['linear'],
            'rms_error_wiener': means['wiener'],
            'ratio': _ratio(means['wiener'], means['linear'])}


def _measured(results, fits):
    """
    Return the Wiener and linear fits' trials for the model study to reuse.

    The paper model's feedforward is the Wiener fit's, the linear model's the
    linear fit's: their extrapolation trials and ILC-BF per reference (steps
    5-6) are the ones the model study would run again.
    """
    flex = results['task_flexibility']['references']
    extra = results['extrapolation']['references']
    return {mode: {'spec': _spec_of(fits[mode]),
                   'extrapolation': [r[f'rms_{mode}'] for r in extra],
                   'mass_parameters': [r[f'theta2_{mode}'] for r in flex]}
            for mode in ('wiener', 'linear')}


_Target = namedtuple('_Target', 'name what target value check kind')

#: The targets of docs/method.md; ``value`` is None for those measured elsewhere.
TARGETS = (
    _Target('noilc_floor', f'NOILC: best rms after <= {FLOOR_TRIALS} updates / noise floor',
            f'<= {FLOOR_FACTOR}', lambda r: r['noilc']['floor_ratio_after_10'],
            lambda v: v <= FLOOR_FACTOR, 'ratio'),
    _Target('phi', 'Wiener fit: phi / i_max - 1', 'within 3 %',
            lambda r: r['wiener_fit']['phi_error'], lambda v: abs(v) <= 0.03, 'signed'),
    _Target('theta2', 'Wiener fit: theta2 / (m/Kf) - 1', 'within 1 %',
            lambda r: r['wiener_fit']['theta2_error'], lambda v: abs(v) <= 0.01, 'signed'),
    _Target('spread_wiener', 'task flexibility: spread of theta2, Wiener', '<= 0.5 %',
            lambda r: r['task_flexibility']['spread_wiener'], lambda v: v <= 0.005, 'percent'),
    _Target('spread_ratio', 'task flexibility: spread linear / spread Wiener', '>= 6',
            lambda r: r['task_flexibility']['ratio'], lambda v: v >= 6.0, 'ratio'),
    _Target('extrapolation', 'extrapolation: rms Wiener / rms linear', '<= 0.25',
            lambda r: r['extrapolation']['ratio'], lambda v: v <= 0.25, 'ratio'),
    _Target('noilc_speed', 'NOILC update at N = 1e6 (benchmarks)', '<= 1 s, O(N) memory',
            None, None, None),
    _Target('fit_speed', 'Wiener fit at N = 1e5 (benchmarks)', '<= 2 s', None, None, None),
    _Target('lockstep_rate', 'lockstep loop through topics (ROS tests)',
            '>= 70 % of raw rclpy rate', None, None, None),
    _Target('realtime_misses', 'realtime loop, 1 and 2 kHz, node set (benchmarks)',
            '<= 1.1 x plain-rclpy floor', None, None, None),
)


def _evaluate_targets(results):
    """Return every target with its measured value and ``met`` (None: not measured here)."""
    out = []
    for t in TARGETS:
        value = t.value(results) if t.value else None
        out.append({'name': t.name, 'what': t.what, 'target': t.target, 'measured': value,
                    'kind': t.kind, 'met': None if value is None else bool(t.check(value))})
    return out


def run_experiment(config, driver, progress=print, config_path=None):
    """
    Run the paper's evaluation through a driver (see the module docstring).

    Parameters
    ----------
    config : wirebonder_ff.core.config.Config
        The configuration (also the one the driver's machine runs).
    driver : object
        A driver of the protocol in the module docstring.
    progress : callable
        ``progress(message)`` for progress lines.
    config_path : str or pathlib.Path, optional
        Recorded in the results.

    Returns
    -------
    dict
        The results (the keys of docs/contracts.md, results.json, and more); ``signals`` holds the
        numpy arrays of Fig. 4 and is not meant for ``results.json``.

    """
    t0 = time.perf_counter()
    plant, model, truth = _plant_summary(config)
    results = {'mode': getattr(driver, 'mode', 'nodes'),
               'config': None if config_path is None else str(config_path),
               'version': __version__, 'plant': plant, 'model': model, 'truth': truth}
    trials = config['ilc_learner']['ilc.trials']
    bode = None
    if config['reproduce']['identify']:
        progress('[0/6] identification of the nominal model (excitation trials)')
        results['identification'], bode = identification_step(config, driver, progress)
    progress(f'[1/6] NOILC on the training task ({trials} trials)')
    driver.set_task(config.task)
    noilc = driver.noilc(trials)
    floor = noise_floor_rms(config, len(noilc['reference']))
    results['noilc'] = _noilc_summary(noilc['rms_error'], floor)
    results['noilc']['servo'] = servo_counts(noilc.get('records', []))  # late/lost per trial
    for name in ('saturation_slope', 'friction'):  # what NOILC learned through
        results['noilc'][name] = noilc.get(name)
    progress(f'      noise floor {floor:.3e} m, last trial {noilc["rms_error"][-1]:.3e} m')
    progress('[2/6] control-relevant fit (Wiener and linear)')
    fits = driver.fit()
    results['wiener_fit'], results['linear_fit'] = _fit_summaries(
        fits, truth, float(np.max(np.abs(noilc['feedforward']))))
    progress(f'      theta {fits["wiener"]["theta"]}, phi {fits["wiener"]["phi"]}')
    progress('[3/6] fitted feedforwards on the training task')
    results['training'], signals = _training_trials(config, driver, noilc, fits)
    progress('[4/6] cost landscape')
    results['landscape'] = _landscape(config, noilc, fits['wiener'],
                                      results.get('identification'))
    progress('[5/6] task flexibility (ILC-BF per reference)')
    results['task_flexibility'] = _task_flexibility(config, driver, progress)
    progress('[6/6] extrapolation to unseen references')
    results['extrapolation'] = _extrapolation(config, driver, fits)
    progress('      feedforward models: extrapolation and ILC-BF per reference')
    results.update(model_study(config, driver, fits, floor, progress,
                               known=_measured(results, fits)))
    results['targets'] = _evaluate_targets(results)
    results['seconds'] = time.perf_counter() - t0
    results['signals'] = {**signals, **bode_signals(bode)}
    return results


def _parser():
    """Return the command-line parser."""
    parser = argparse.ArgumentParser(
        prog='reproduce', description="Run the paper's experiment end to end and write "
        'results.json, figures and report.md.')
    parser.add_argument('--config', required=True, help='YAML in the node: ros__parameters '
                        'form of config/')
    parser.add_argument('--output', required=True, help='output directory (created)')
    parser.add_argument('--offline', action='store_true',
                        help='run the core simulation in this process instead of the node set')
    parser.add_argument('--attach', action='store_true',
                        help='drive a node set that is already running (same ROS_DOMAIN_ID) '
                        'instead of starting one')
    parser.add_argument('--mode', choices=MODES, default=None,
                        help='set the mode of plant_simulator and controller (realtime: the '
                        'node set on the wall clock; not with --offline)')
    parser.add_argument('--quiet', action='store_true',
                        help='no progress lines (the results table is still printed)')
    return parser


def _fail(message, code):
    """Print a one-line error and return the exit code."""
    print(f'reproduce: error: {message}', file=sys.stderr)
    return code


def _make_driver(args, config, progress):
    """Return the offline driver, or the node-set driver unless --offline."""
    if args.offline:
        return OfflineDriver(config, progress)
    try:
        from wirebonder_ff.node_driver import NodeSetDriver
    except ImportError as err:
        raise DriverUnavailable(f'the node-set driver (wirebonder_ff.node_driver) cannot be '
                                f'imported: {err}; use --offline for the in-process '
                                'simulation') from None
    return NodeSetDriver(args.config, progress=progress, attach=args.attach,
                         log_dir=Path(args.output) / 'node_logs')


def _run(args, config, output, progress):
    """Run the experiment with the chosen driver and write every output."""
    driver = _make_driver(args, config, progress)
    try:
        with TrialBagWriter(output / TRIALS_BAG, config.plant.sample_time,
                            overwrite=True) as bag:
            detach = record_driver(driver, bag)
            try:
                results = run_experiment(config, driver, progress, config_path=args.config)
            finally:
                detach()
    finally:
        driver.close()
    write_spec_params(output / FILE_NAME, chosen_spec(results))
    write_results(results, output)
    make_figures(results, results['signals'], output)
    write_bode(results['signals'], output)
    write_report(results, output)
    return results


def main(argv=None):
    """
    Run ``reproduce`` from the command line.

    Parameters
    ----------
    argv : list of str, optional
        Arguments (default ``sys.argv[1:]``).

    Returns
    -------
    int
        0 if the experiment ran (targets met or not), 1 if it failed on the way,
        2 for bad arguments or configuration.

    """
    try:
        args = _parser().parse_args(argv)
    except SystemExit as exc:  # argparse has printed the usage and the error
        return exc.code
    try:
        config = load_config(args.config)
    except (OSError, ValueError) as err:
        return _fail(f'bad configuration: {err}', 2)
    output = Path(args.output)
    try:
        output.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        return _fail(f'cannot create the output directory: {err}', 2)
    if args.mode is not None:
        if args.offline and args.mode == 'realtime':
            return _fail('--mode realtime runs the node set on the wall clock; the offline '
                         'core has no wall clock (drop --offline)', 2)
        try:
            path, config = mode_config(args.config, output, args.mode)
        except (OSError, ValueError) as err:
            return _fail(f'bad configuration for {args.mode}: {err}', 2)
        args.config = str(path)
    progress = _silent if args.quiet else (lambda msg: print(msg, flush=True))
    try:
        results = _run(args, config, output, progress)
    except DriverUnavailable as err:
        return _fail(str(err), 2)
    except (RuntimeError, TimeoutError) as err:
        return _fail(f'the experiment failed: {err}', 1)
    rows = target_rows(results)
    print(targets_table(results))
    missed = [what for what, _, _, met in rows if met == 'NO']
    print(f'{sum(met == "yes" for *_, met in rows)} of {sum(met != "-" for *_, met in rows)} '
          f'targets met here' + (f'; missed: {"; ".join(missed)}' if missed else '')
          + f'; the experiment took {results["seconds"]:.1f} s. Wrote results.json, '
          f'report.md and the figures to {output}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
