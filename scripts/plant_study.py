#!/usr/bin/env python3
"""
Measure the method on the deviating test plants of wirebonder_ff.plant_variants.

For each variant it runs the core of ``reproduce --offline`` in this process:
the identification of the nominal model (excitation trials, FRF, fit; off with
``--no-identify``), NOILC on the training task (``--trials``, default the config's ``ilc.trials``),
the noise floor (rms of S v of the simulated machine's linear part), and the
control-relevant Wiener fit, and prints one row: first-trial max|e| against
error_limit, whether a trial aborted, the NOILC best rms / floor within 10
trials, the peak NOILC current / i_max, the phi and theta2 errors of the fit, the
identified m/Kf and flexible-mode errors and the robustness margin of NOILC.

    python scripts/plant_study.py [--only NAME ...] [--trials N] [--error-limit M]
                                  [--config FILE] [--json OUT] [--no-identify]
                                  [--seeds S [S ...]]

With ``--seeds`` every variant runs once per encoder-noise seed (``seed`` of the
plant simulator; default the config's) and the rows are named ``NAME@seed``.
"""

import argparse
from dataclasses import replace
import json
import math
from pathlib import Path
import sys
import time

import numpy as np
from wirebonder_ff.core.frf import IdentificationError
from wirebonder_ff.core.learning import LearningError
from wirebonder_ff.offline_driver import OfflineDriver
from wirebonder_ff.plant_variants import config_for, variant, variant_names, VARIANTS
from wirebonder_ff.reproduce import FLOOR_TRIALS, noise_floor_rms
import yaml


def _relative(value, truth):
    return None if value is None or not math.isfinite(value) else value / truth - 1.0


def _identify(driver, config, row):
    """Identify the nominal model; record the errors against the simulated truth."""
    row['m_kf_error'] = row['flex_error'] = row['ident'] = None
    try:
        res = driver.learner.identify(driver.backend)
    except (IdentificationError, LearningError) as err:
        row['failure'] = f'identify: {err}'
        return
    p = config.plant
    row['ident'] = res.as_dict()
    row['m_kf_error'] = _relative(res.mass_over_kf, p.mass / p.motor_constant)
    if p.flex_frequency_hz > 0.0:
        found = [f for f, _ in res.flex_modes]
        row['flex_error'] = (_relative(min(found, key=lambda f: abs(f - p.flex_frequency_hz)),
                                       p.flex_frequency_hz) if found else math.inf)


def study(v, base, trials, error_limit, identify=True, seed=None):
    """Run the identification, NOILC and the fit on one variant; return a row dict."""
    controller = {} if error_limit is None else {'error_limit': error_limit}
    if seed is not None:
        v = replace(v, name=f'{v.name}@{seed}', plant={**v.plant, 'seed': int(seed)})
    config = config_for(v, base, controller)
    trials = trials or config['ilc_learner']['ilc.trials']
    driver = OfflineDriver(config)
    records = []
    row = {'name': v.name, 'error_limit': config['controller']['error_limit'],
           'substeps': config.plant.substeps}
    t0 = time.perf_counter()
    failure = None
    row['failure'] = None
    if identify:
        _identify(driver, config, row)
    run = driver.backend.run

    def recorded(spec):  # every trial, also one that aborts (run_ilc then raises)
        rec = run(spec)
        records.append(rec)
        return rec

    driver.backend.run = recorded
    try:
        driver.learner.run_ilc(driver.backend, trials)
    except LearningError as err:
        failure = str(err)
    row['robustness'] = driver.learner.robustness_report()
    first = records[0] if records else None
    row['first_max_e'] = None if first is None else float(np.max(np.abs(first.e)))
    row['aborted'] = [j + 1 for j, rec in enumerate(records) if rec.meta.get('aborted')]
    row['failure'] = '; '.join(x for x in (row['failure'], failure) if x) or None
    failure = row['failure'] if failure else None
    row['rms'] = [rec.rms_error for rec in records]
    rms = [rec.rms_error for rec in records if not rec.meta.get('aborted')]
    floor = noise_floor_rms(config, len(driver.backend.reference))
    row['floor'] = floor
    row['best_over_floor'] = min(rms[:FLOOR_TRIALS + 1]) / floor if rms else None
    ok = [rec for rec in records if not rec.meta.get('aborted')]
    row['peak_over_i_max'] = (float(np.max(np.abs(ok[-1].f))) / config.plant.i_max
                              if ok else None)
    row['phi_error'] = row['theta2_error'] = row['phi'] = None
    if failure is None and ok:
        try:
            fit = driver.fit()['wiener']
            p = config.plant
            row['phi'] = fit['phi']
            row['phi_error'] = _relative(fit['phi'] if fit['phi'] is not None else math.inf,
                                         p.i_max)
            row['theta2_error'] = _relative(fit['theta'][1], p.mass / p.motor_constant)
        except (LearningError, ValueError, RuntimeError) as err:
            row['failure'] = f'fit: {err}'
    row['seconds'] = time.perf_counter() - t0
    return row


def _fmt(value, spec):
    return 'n/a' if value is None else format(value, spec)


def _pct(value):
    return 'n/a' if value is None else f'{100 * value:+.2f} %'


def _robust(report):
    if report is None:
        return 'n/a', 'n/a'
    cutoff = report['cutoff_hz']
    shown = 'none' if cutoff is None else f'{cutoff:.0f} Hz'
    if not report.get('applied', True):
        shown += ' (off)'
    return shown, f'{report["margin"]:.2f}'


def print_table(rows):
    """Print the rows as an aligned text table."""
    header = ('variant', 'M', 'trial-1 max|e| / limit', 'aborted', 'best/floor (10)',
              'peak u/i_max', 'phi err', 'theta2 err', 'm/Kf err', 'mode err', 'Q cutoff',
              'margin', 's')
    lines = [header]
    for r in rows:
        first = 'n/a' if r['first_max_e'] is None else \
            f'{r["first_max_e"] * 1e3:.3g} mm / {r["error_limit"] * 1e3:.3g} mm'
        aborted = 'no' if not r['aborted'] else 'trial ' + ','.join(map(str, r['aborted']))
        lines.append((r['name'], str(r['substeps']), first, aborted,
                      _fmt(r['best_over_floor'], '.3g'), _fmt(r['peak_over_i_max'], '.3f'),
                      'n/a' if r['phi_error'] is None else f'{100 * r["phi_error"]:+.2f} %',
                      'n/a' if r['theta2_error'] is None else
                      f'{100 * r["theta2_error"]:+.2f} %', _pct(r.get('m_kf_error')),
                      _pct(r.get('flex_error')), *_robust(r.get('robustness')),
                      f'{r["seconds"]:.0f}'))
    widths = [max(len(line[i]) for line in lines) for i in range(len(header))]
    for k, line in enumerate(lines):
        print(' | '.join(c.ljust(w) for c, w in zip(line, widths)).rstrip())
        if k == 0:
            print('-+-'.join('-' * w for w in widths))
    for r in rows:
        if r['failure']:
            print(f'{r["name"]}: {r["failure"]}')


def main(argv=None):
    """Run the study; return the exit code."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--only', nargs='+', metavar='NAME',
                        help=f'variants to run (default all: {", ".join(variant_names())})')
    parser.add_argument('--trials', type=int, default=None,
                        help="NOILC trials (default: the config's ilc.trials)")
    parser.add_argument('--error-limit', type=float, default=None,
                        help="controller error_limit [m] (default: the config's)")
    parser.add_argument('--config', type=Path, default=None,
                        help='base configuration YAML (default: the parameter defaults)')
    parser.add_argument('--json', type=Path, default=None, help='also write the rows here')
    parser.add_argument('--no-identify', dest='identify', action='store_false',
                        help='keep the configured nominal model (no excitation trials)')
    parser.add_argument('--seeds', nargs='+', type=int, default=[None], metavar='S',
                        help='encoder-noise seeds: one row per variant and seed')
    args = parser.parse_args(argv)
    base = None
    if args.config is not None:
        base = yaml.safe_load(args.config.read_text(encoding='utf-8'))
    try:
        chosen = [variant(n) for n in args.only] if args.only else list(VARIANTS)
    except KeyError as err:
        parser.error(err.args[0])
    rows = []
    for v in chosen:
        print(f'{v.name}: {v.description}', file=sys.stderr, flush=True)
        for seed in args.seeds:
            rows.append(study(v, base, args.trials, args.error_limit, args.identify, seed))
    print_table(rows)
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1) + '\n', encoding='utf-8')
    return 0


if __name__ == '__main__':
    sys.exit(main())
