"""
Learn from trials recorded as a rosbag2: the control-relevant fit on recorded NOILC trials.

``python -m wirebonder_ff.learn --bag DIR --config FILE [--output DIR] [--task-id ID]
[--namespace NS]`` (also the ``learn`` executable)

The bag holds ``trial/record`` messages (std_msgs/Float64MultiArray, the
controller's layout; :mod:`wirebonder_ff.recording`), written by the learner or
``reproduce``, or by ``ros2 bag record /trial/record`` on a machine whose drive
and controller speak the topic contract. The configuration gives what the fit
needs besides the trial: the learner's nominal model (``model.*``), the
controller's feedback gains and servo rate (``SP_hat``), ``fit.grid_points`` and
``ilc.max_bad_fraction``.

What is learned is chosen from the records' metadata (:func:`learn_from_records`,
which dispatches on :func:`trial_kind`):

- ``noilc`` trials (``feedforward`` none or ilc, and the first trial of a fresh
  run with ``ilc.initial`` nominal: a ``linear`` trial directly followed by an
  ``ilc`` one, :func:`trial_kinds`): the fit runs on one of them,
  chosen as the learner itself does (:func:`select_noilc_trial`): the last NOILC
  run in the bag (it starts at its trial with no feedforward or the nominal linear
  one), its last trial
  that is not aborted and has at most ``ilc.max_bad_fraction`` rejected, lost or
  late samples, or the best trial of that run when the last one is more than
  10 % worse than it.
- ``excitation`` trials (identification of the plant model): not built yet;
  :data:`LEARNING_STEPS` is the hook where it goes, and the summary says the
  trials were seen and not used.

Written to ``--output`` (default: the current folder): ``learned_params.yaml``
(:mod:`wirebonder_ff.learned_params`) and ``learn_summary.json``. Exit codes: 0
learned, 1 the bag holds nothing to learn from or the fit failed, 2 bad
arguments, configuration or bag.
"""

import argparse
import json
import math
from pathlib import Path
import sys
import time

import numpy as np

from .bag_reader import read_trial_records
from .core.config import load_config
from .core.learning import FeedforwardLearner, LearningError
from .core.reference import task_reference
from .learned_params import controller_key, FILE_NAME, write_learned_params
from .recording import BagError

__all__ = ['SUMMARY_NAME', 'LEARNING_STEPS', 'trial_kind', 'trial_kinds',
           'select_noilc_trial', 'fit_noilc', 'learn_from_records', 'learn_from_bag', 'main']

SUMMARY_NAME = 'learn_summary.json'
#: Last NOILC trial worse than this times the best of its run: the best is fitted.
KEEP_BEST_FACTOR = 1.1


def _learner(config):
    """Return the FeedforwardLearner of a configuration's ilc_learner parameters."""
    return FeedforwardLearner.from_parameters(config['ilc_learner'],
                                              config['controller']['servo_rate_hz'])


def trial_kind(meta):
    """
    Return what a trial can be learned for, from its metadata.

    Returns
    -------
    str
        ``'excitation'`` (``meta['excitation']`` set, or ``feedforward``
        excitation), ``'noilc'`` (``feedforward`` none or ilc) or
        ``'feedforward'`` (a trial of a fitted feedforward: not learned from).

    """
    if meta.get('excitation') or meta.get('feedforward') == 'excitation':
        return 'excitation'
    if meta.get('feedforward') in ('none', 'ilc'):
        return 'noilc'
    return 'feedforward'


def trial_kinds(records):
    """
    Return the kind of every trial (:func:`trial_kind`), in the order they ran.

    A fresh NOILC run with ``ilc.initial`` nominal starts with the nominal linear
    feedforward: a ``linear`` trial directly followed by an ``ilc`` trial of the
    same task is that run's first trial, ``noilc`` (``ilc`` trials come from
    NOILC only; fitted feedforward and ILC-BF trials are linear, wiener or model).

    Returns
    -------
    list of str
        One kind per record.

    """
    kinds = [trial_kind(r.meta) for r in records]
    for i in range(len(records) - 1):
        this, after = records[i].meta, records[i + 1].meta
        if kinds[i] == 'feedforward' and this.get('feedforward') == 'linear' and \
                after.get('feedforward') == 'ilc' and \
                after.get('task_id') == this.get('task_id'):
            kinds[i] = 'noilc'
    return kinds


def _bad_fraction(record):
    meta = record.meta
    bad = meta.get('rejected', 0) + meta.get('lost', 0) + meta.get('late', 0)
    return bad / max(record.signals.shape[1], 1)


def select_noilc_trial(records, max_bad_fraction=0.01):
    """
    Choose the NOILC trial to fit, as the learner does (see the module docstring).

    Parameters
    ----------
    records : list of TrialRecord
        NOILC trials of one task, in the order they ran (:func:`trial_kinds`:
        a run starts at its ``none`` or nominal ``linear`` trial).
    max_bad_fraction : float
        Trials with more rejected, lost or late samples are not used [-].

    Returns
    -------
    tuple
        ``(record, rule)``; ``rule`` is ``'last'`` or ``'best'``.

    Raises
    ------
    LearningError
        If no trial of the last run can be used.

    """
    starts = [i for i, r in enumerate(records)
              if r.meta.get('feedforward') in ('none', 'linear')]
    run = records[starts[-1]:] if starts else list(records)
    usable = [r for r in run if not r.meta.get('aborted') and r.signals.shape[1] > 0
              and _bad_fraction(r) <= max_bad_fraction]
    if not usable:
        raise LearningError(f'none of the {len(run)} trials of the last NOILC run can be '
                            'used (aborted, or too many rejected, lost or late samples)')
    best = min(usable, key=lambda r: r.rms_error)
    last = usable[-1]
    if last.rms_error > KEEP_BEST_FACTOR * best.rms_error:
        return best, 'best'
    return last, 'last'


def _check_reference(config, record):
    """Refuse a configuration whose task, at its servo rate, is not the recorded one."""
    task = config.task
    if record.meta.get('task_id') != task.task_id:
        return False
    r = task_reference(task, config.plant.sample_time)
    if r.shape != record.r.shape or not np.allclose(r, record.r, rtol=0.0, atol=1e-12):
        raise BagError(f'the recorded reference of task {task.task_id} ({record.r.size} '
                       f"samples) is not the configuration's task at "
                       f'{config["controller"]["servo_rate_hz"]:g} Hz ({r.size} samples): '
                       'is it the configuration of the machine that recorded the bag?')
    return True


def fit_noilc(records, config):
    """
    Run the control-relevant fit on recorded NOILC trials of one task.

    Parameters
    ----------
    records : list of TrialRecord
        NOILC trials of one task, in the order they ran.
    config : wirebonder_ff.core.config.Config
        Nominal model, gains, servo rate and fit settings.

    Returns
    -------
    dict
        ``feedforward`` (mode, theta, phi for the params file), ``wiener`` and
        ``linear`` (``WienerFit.as_dict()``), ``trial`` (the fitted trial's id,
        rms error [m], the rule that chose it), ``config_task`` (whether the
        configuration's task is the recorded one).

    """
    record, rule = select_noilc_trial(records, config['ilc_learner']['ilc.max_bad_fraction'])
    same_task = _check_reference(config, record)
    learner = _learner(config)
    learner.reference = record.r.copy()
    learner.feedforward = record.f.copy()
    learner.task_id = record.meta.get('task_id')
    wiener = learner.fit(config.plant.sample_time, config.gains,
                         config['controller']['servo.delay_samples'])
    finite = math.isfinite(wiener.phi)
    return {'feedforward': {'mode': 'wiener' if finite else 'linear',
                            'theta': [float(v) for v in wiener.theta],
                            'phi': float(wiener.phi) if finite else None},
            'wiener': wiener.as_dict(), 'linear': learner.linear.as_dict(),
            'phi_over_peak_noilc': (float(wiener.phi / np.max(np.abs(record.f)))
                                    if finite else None),
            'trial': {'trial_id': record.meta.get('trial_id'), 'rule': rule,
                      'rms_error': record.rms_error, 'samples': int(record.r.size),
                      'noilc_trials': len(records)},
            'config_task': same_task}


#: Learning steps by trial kind (:func:`trial_kind`): ``step(records, config) -> dict``.
#: ``excitation`` (identification of the model from excitation trials) is not built yet.
LEARNING_STEPS = {'noilc': fit_noilc}


def learn_from_records(records, config, task_id=None):
    """
    Learn what the records allow, dispatching on their metadata.

    Parameters
    ----------
    records : list of TrialRecord
        Trials in the order they ran (several tasks allowed).
    config : wirebonder_ff.core.config.Config
        The configuration of the machine.
    task_id : str, optional
        Use the trials of this task; default: the learnable trials must all be
        of one task.

    Returns
    -------
    dict
        ``task_id``, ``trials`` (count per kind), one entry per step that ran
        (``noilc``), and ``not_learned`` (kinds seen without a step).

    Raises
    ------
    BagError
        Learnable trials of several tasks and no ``task_id``.
    LearningError
        Nothing to learn from.

    """
    by_kind = {}
    for rec, kind in zip(records, trial_kinds(records)):
        if task_id is None or rec.meta.get('task_id') == task_id:
            by_kind.setdefault(kind, []).append(rec)
    summary = {'trials': {k: len(v) for k, v in by_kind.items()}, 'not_learned': []}
    learnable = [k for k in by_kind if k != 'feedforward']
    tasks = sorted({r.meta.get('task_id') for k in learnable for r in by_kind[k]})
    if len(tasks) > 1:
        raise BagError(f'trials of different tasks mixed: task_id {", ".join(tasks)}; choose '
                       'one with --task-id')
    summary['task_id'] = tasks[0] if tasks else task_id
    for kind in learnable:
        step = LEARNING_STEPS.get(kind)
        if step is None:
            summary['not_learned'].append(kind)
            continue
        summary[kind] = step(by_kind[kind], config)
    if not any(k in summary for k in LEARNING_STEPS):
        seen = ', '.join(f'{n} {k}' for k, n in summary['trials'].items()) or 'none'
        raise LearningError(f'nothing to learn from: no NOILC trials (trials seen: {seen})')
    return summary


def learn_from_bag(bag, config, output, task_id=None, namespace=''):
    """
    Read a bag, learn, and write ``learned_params.yaml`` and ``learn_summary.json``.

    Parameters
    ----------
    bag : str or pathlib.Path
        The bag folder.
    config : wirebonder_ff.core.config.Config
        The configuration.
    output : str or pathlib.Path
        Output folder (created).
    task_id : str, optional
        See :func:`learn_from_records`.
    namespace : str
        Namespace of the controller the params file is for.

    Returns
    -------
    dict
        The summary (also in ``learn_summary.json``).

    """
    t0 = time.perf_counter()
    records = read_trial_records(bag, task_id=task_id, mixed_tasks=True)
    summary = {'bag': str(bag), **learn_from_records(records, config, task_id)}
    output = Path(output)
    ff = summary['noilc']['feedforward']
    params = write_learned_params(output / FILE_NAME, ff['mode'], ff['theta'], ff['phi'],
                                  controller_key(namespace))
    summary['learned_params'] = str(params)
    summary['seconds'] = time.perf_counter() - t0
    path = output / SUMMARY_NAME
    path.write_text(json.dumps(summary, indent=1) + '\n', encoding='utf-8')
    return summary


def _parser():
    parser = argparse.ArgumentParser(
        prog='learn', description='Fit the feedforward on NOILC trials recorded in a '
        'rosbag2 and write learned_params.yaml and learn_summary.json.')
    parser.add_argument('--bag', required=True, help='the bag folder (metadata.yaml inside)')
    parser.add_argument('--config', required=True, help='YAML in the node: ros__parameters '
                        'form of config/ (nominal model, gains, servo rate)')
    parser.add_argument('--output', default='.', help='output folder (default: here)')
    parser.add_argument('--task-id', default=None, help='learn from the trials of this '
                        'task (needed when the bag holds NOILC trials of several)')
    parser.add_argument('--namespace', default='', help='namespace of the controller the '
                        'params file is for (default: the root)')
    return parser


def main(argv=None):
    """
    Run ``learn`` from the command line.

    Returns
    -------
    int
        0 learned, 1 nothing to learn or the fit failed, 2 bad arguments,
        configuration or bag.

    """
    try:
        args = _parser().parse_args(argv)
    except SystemExit as exc:
        return exc.code
    try:
        config = load_config(args.config)
    except (OSError, ValueError) as err:
        print(f'learn: error: bad configuration: {err}', file=sys.stderr)
        return 2
    try:
        summary = learn_from_bag(args.bag, config, args.output, args.task_id, args.namespace)
    except BagError as err:
        print(f'learn: error: bad bag: {err}', file=sys.stderr)
        return 2
    except (LearningError, ValueError, OSError) as err:
        print(f'learn: error: {err}', file=sys.stderr)
        return 1
    fit, trial = summary['noilc'], summary['noilc']['trial']
    ff = fit['feedforward']
    print(f'learned from trial {trial["trial_id"]} ({trial["rule"]} of the last NOILC run, '
          f'rms error {trial["rms_error"]:.3e} m) of task {summary["task_id"]}: '
          f'{ff["mode"]} theta {ff["theta"]}, phi {ff["phi"]}')
    for kind in summary['not_learned']:
        print(f'learn: {summary["trials"][kind]} {kind} trials seen, not learned from '
              '(not built yet)')
    print(f'wrote {summary["learned_params"]} and '
          f'{Path(args.output) / SUMMARY_NAME}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
