#!/usr/bin/env python3
"""
Measure the feedforward models on the deviating test plants of wirebonder_ff.plant_variants.

For each variant it runs the whole of ``reproduce --offline`` in this process
(:func:`wirebonder_ff.reproduce.run_experiment`, ``models.ilc_bf`` as given,
default all) and prints one row per variant: the best model, its
extrapolation rms over the linear feedforward's and over the noise floor, its
mass-parameter spread, the best model's cross-validated cost over the paper
model's, and the same figures for the paper's model. A variant whose run
fails with a trial beyond error_limit is run again with ``--retry-error-limit``
(say so when quoting it). ``--friction`` runs the friction plants beyond the
catalogue (``plant_variants.FRICTION_VARIANTS``) instead. ``--pole-pitch`` gives
the learner the ripple period of each plant with a force ripple as
``fit.ripple_period``, as a user who reads the motor's pole pitch off its data
sheet would (the default: the period is estimated from the trials).

    python scripts/model_study.py [--only NAME ...] [--friction] [--ilc-bf chosen|all]
                                  [--pole-pitch] [--retry-error-limit M] [--json OUT]
"""

import argparse
import json
import sys
import time

from wirebonder_ff.offline_driver import OfflineDriver
from wirebonder_ff.plant_variants import (config_for, FRICTION_VARIANTS, variant, variant_names,
                                          VARIANTS)
from wirebonder_ff.reproduce import run_experiment


def _silent(*_args, **_kwargs):
    """Discard a progress message."""


def _pole_pitch(v):
    """Return the force ripple period of a variant's plant [m], 0 without a ripple."""
    values = config_for(v).values['plant_simulator']
    return values['force_ripple.period'] if values['force_ripple.amplitude'] > 0.0 else 0.0


def _run(v, ilc_bf, error_limit, pole_pitch=False):
    controller = {} if error_limit is None else {'error_limit': error_limit}
    base = {'ilc_learner': {'ros__parameters': {'fit.ripple_period': _pole_pitch(v)}}} \
        if pole_pitch else None
    config = config_for(v, base, controller)
    config.values['reproduce']['models.ilc_bf'] = ilc_bf
    driver = OfflineDriver(config)
    results = run_experiment(config, driver, _silent)
    results.pop('signals', None)
    return results


def study(v, ilc_bf, retry_error_limit, pole_pitch=False):
    """Run reproduce on one variant; return a row dict."""
    t0 = time.perf_counter()
    row = {'name': v.name, 'error_limit': None, 'failure': None,
           'given_ripple_period': _pole_pitch(v) if pole_pitch else 0.0}
    try:
        results = _run(v, ilc_bf, None, pole_pitch)
    except (RuntimeError, ValueError) as err:
        row['first_failure'] = str(err)
        row['error_limit'] = retry_error_limit
        try:
            results = _run(v, ilc_bf, retry_error_limit, pole_pitch)
        except (RuntimeError, ValueError) as err2:
            row['failure'] = str(err2)
            row['seconds'] = time.perf_counter() - t0
            return row
    best = results['best_model']
    models = results['models']
    row.update(best=best, models=models, model_choice=results['model_choice'],
               floor=results['noilc']['noise_floor_rms'],
               noilc_over_floor=results['noilc']['floor_ratio_after_10'])
    row['seconds'] = time.perf_counter() - t0
    return row


def _f(value, spec='.3g', scale=1.0, suffix=''):
    return 'n/a' if value is None else format(value * scale, spec) + suffix


def print_table(rows):
    """Print the rows as an aligned text table."""
    header = ('variant', 'limit', 'best', 'ext/lin', 'ext/floor', 'spread', 'cv best/paper',
              'paper ext/floor', 'paper spread', 'NOILC/floor', 's')
    lines = [header]
    for r in rows:
        if r['failure']:
            lines.append((r['name'], _f(r['error_limit'], 'g'), 'failed') + ('',) * 8)
            continue
        b, p = r['models'][r['best']], r['models'].get('paper', {})
        lines.append((r['name'], 'default' if r['error_limit'] is None else
                      f'{r["error_limit"]:g} m', r['best'],
                      _f(b['extrapolation_over_linear']), _f(b['extrapolation_over_floor']),
                      _f(b['spread'], '.3g', 100.0, ' %'),
                      _f(r['model_choice'].get('best_over_paper_cv')),
                      _f(p.get('extrapolation_over_floor')),
                      _f(p.get('spread'), '.3g', 100.0, ' %'), _f(r['noilc_over_floor']),
                      f'{r["seconds"]:.0f}'))
    widths = [max(len(line[i]) for line in lines) for i in range(len(header))]
    for k, line in enumerate(lines):
        print('| ' + ' | '.join(c.ljust(w) for c, w in zip(line, widths)) + ' |')
        if k == 0:
            print('|-' + '-|-'.join('-' * w for w in widths) + '-|')
    for r in rows:
        for key in ('first_failure', 'failure'):
            if r.get(key):
                print(f'{r["name"]} ({key}): {r[key]}')


def main(argv=None):
    """Run the study; return the exit code."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--only', nargs='+', metavar='NAME',
                        help=f'variants to run (default all: {", ".join(variant_names())})')
    parser.add_argument('--ilc-bf', choices=('chosen', 'all'), default='all',
                        help='models relearned by ILC-BF per reference (models.ilc_bf)')
    parser.add_argument('--retry-error-limit', type=float, default=0.02,
                        help='error_limit [m] of the second run of a variant that aborted')
    parser.add_argument('--json', default=None, help='also write the rows here')
    parser.add_argument('--friction', action='store_true',
                        help='the friction plants of plant_variants.FRICTION_VARIANTS')
    parser.add_argument('--pole-pitch', action='store_true',
                        help="give the learner each plant's ripple period (fit.ripple_period)")
    args = parser.parse_args(argv)
    try:
        chosen = [variant(n) for n in args.only] if args.only else \
            list(FRICTION_VARIANTS if args.friction else VARIANTS)
    except KeyError as err:
        parser.error(err.args[0])
    rows = []
    for v in chosen:
        print(f'{v.name}: {v.description}', file=sys.stderr, flush=True)
        rows.append(study(v, args.ilc_bf, args.retry_error_limit, args.pole_pitch))
    print_table(rows)
    if args.json is not None:
        with open(args.json, 'w', encoding='utf-8') as handle:
            json.dump(rows, handle, indent=1, default=str)
    return 0


if __name__ == '__main__':
    sys.exit(main())
