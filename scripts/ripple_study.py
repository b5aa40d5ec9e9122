#!/usr/bin/env python3
"""
Measure the force ripple the identification reads off its excitation trials.

For each case it runs the learner's identification (the out-and-back
multisine excitation on the core simulation, FRF, model fit and
``core/force_ripple.py``) in this process and prints one row: whether a ripple
was found, the period and its error against the plant's, the amplitude, the
phase error, the share of the non-periodic error it explains and its std.

The cases: ripples of 0.5-5 % over 5-60 mm added to test plants of
``plant_variants`` far from the default (heavy with a 300 Hz mode, Kf -30 %,
5 % friction, a 1 kHz current loop, a 2-sample drive delay), and with
``--variants`` every plant of ``plant_variants`` as it is (ripple or not: the
share explained tells a ripple from none).

    python scripts/ripple_study.py [--variants] [--json OUT]
"""

import argparse
import json
import math
import sys
import time

from wirebonder_ff.core.learning import FeedforwardLearner
from wirebonder_ff.core.simulated_backend import SimulationBackend
from wirebonder_ff.plant_variants import config_for, FRICTION_VARIANTS, VARIANTS


def _ripple(amplitude, period, phase=0.0):
    return {'force_ripple.amplitude': amplitude, 'force_ripple.period': period,
            'force_ripple.phase': phase}


#: (variant, extra plant_simulator parameters) of the default cases.
CASES = (
    ('default', _ripple(0.02, 0.02, 1.0)),
    ('default', _ripple(0.01, 0.01)),
    ('default', _ripple(0.02, 0.005)),
    ('default', _ripple(0.02, 0.06)),
    ('default', _ripple(0.005, 0.025)),
    ('default', _ripple(0.05, 0.04, -2.0)),
    ('mass_plus30', {**_ripple(0.02, 0.02), 'flex_frequency_hz': 300.0,
                     'flex_damping': 0.02}),
    ('kf_minus30', _ripple(0.03, 0.035)),
    ('friction_5pct', _ripple(0.02, 0.02)),
    ('current_loop_1khz', _ripple(0.02, 0.02)),
    ('delay_2', _ripple(0.02, 0.02)),
    ('default', _ripple(0.02, 0.0075)),   # one period per excitation period: invisible
)


def measure(name, plant):
    """Identify one plant; return its row."""
    t0 = time.perf_counter()
    config = config_for(name, {'plant_simulator': {'ros__parameters': dict(plant)}})
    learner = FeedforwardLearner.from_parameters(config['ilc_learner'])
    est = learner.identify(SimulationBackend(config)).force_ripple
    truth = config.plant
    row = {'variant': name, 'plant': dict(plant), 'found': est.found,
           'period': est.period, 'amplitude': est.amplitude, 'phase': est.phase,
           'explained': est.explained,
           'period_std': est.period_std if math.isfinite(est.period_std) else None,
           'true_period': truth.ripple_period if truth.ripple_amplitude else None,
           'true_amplitude': truth.ripple_amplitude,
           'seconds': time.perf_counter() - t0}
    if truth.ripple_amplitude:
        row['period_error'] = est.period / truth.ripple_period - 1.0
        row['phase_error'] = math.remainder(est.phase - truth.ripple_phase, 2 * math.pi)
    return row


def _label(row):
    plant = row['plant']
    if not plant.get('force_ripple.amplitude'):
        return row['variant']
    extra = ''.join(f', {k} {v:g}' for k, v in plant.items() if not k.startswith('force_'))
    return (f'{row["variant"]}{extra} + {100 * plant["force_ripple.amplitude"]:g} % / '
            f'{1e3 * plant["force_ripple.period"]:g} mm')


def _std(row):
    """Return the period's std over the period as text ('-' when infinite)."""
    if row['period_std'] is None or not row['period']:
        return '-'
    return f'{100 * row["period_std"] / row["period"]:.2g} %'


def table(rows):
    """Return the rows as a markdown table."""
    out = ['| plant | found | period [mm] | error | amplitude | phase error [rad] | explained '
           '| std / period |', '| --- | --- | --- | --- | --- | --- | --- | --- |']
    for r in rows:
        err = f'{100 * r["period_error"]:+.2f} %' if 'period_error' in r else '-'
        ph = f'{r["phase_error"]:+.3f}' if 'phase_error' in r else '-'
        out.append(f'| {_label(r)} | {"yes" if r["found"] else "no"} | '
                   f'{1e3 * r["period"]:.4g} | {err} | {100 * r["amplitude"]:.3g} % | {ph} | '
                   f'{r["explained"]:.3f} | {_std(r)} |')
    return '\n'.join(out)


def main(argv=None):
    """Run the cases and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--variants', action='store_true',
                        help='every plant of plant_variants as it is instead of the cases')
    parser.add_argument('--json', help='write the rows to this file')
    args = parser.parse_args(argv)
    cases = [(v.name, {}) for v in VARIANTS + FRICTION_VARIANTS] if args.variants else CASES
    rows = []
    for name, plant in cases:
        rows.append(measure(name, plant))
        print(f'{_label(rows[-1])}: {rows[-1]["seconds"]:.1f} s', file=sys.stderr)
    print(table(rows))
    if args.json:
        with open(args.json, 'w') as fh:
            json.dump(rows, fh, indent=1)
    return 0


if __name__ == '__main__':
    sys.exit(main())
