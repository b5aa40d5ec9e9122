"""
Sweeps of the NOILC and fit benchmarks: N = 1e4, 1e5, 1e6, each in a fresh process.

:func:`sweep` reports every run's figures and how the time per sample grows from one
N to the next (1.0 = linear).
"""

import json
import subprocess
import sys

from .common import machine, progress
from ..processes import ProcessGroup

__all__ = ['SWEEP_SAMPLES', 'run_child', 'sweep']

SWEEP_SAMPLES = (10_000, 100_000, 1_000_000)

_KEYS = ('samples', 'seconds', 'setup_seconds', 'first_update_seconds', 'peak_rss_mb',
         'update_rss_increment_mb', 'update_alloc_peak_mb', 'update_alloc_bytes_per_sample',
         'transient_samples', 'cost', 'grid_cost_ratio')


def run_child(argv, timeout=3600.0):
    """Run ``python -m wirebonder_ff.benchmarks ARGV`` in a fresh process; return its JSON."""
    cmd = [sys.executable, '-m', 'wirebonder_ff.benchmarks'] + [str(a) for a in argv]
    with ProcessGroup() as group:
        proc = group.start(cmd, 'benchmark', stdout=subprocess.PIPE)
        out, _ = proc.popen.communicate(timeout=timeout)
    lines = out.strip().splitlines()
    for line in lines[:-1]:
        progress('  ' + line)
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f'{" ".join(cmd)} failed ({proc.returncode}):\n{out}\n{proc.stderr}')
    return json.loads(lines[-1])


def sweep(name, extra):
    """Run benchmark ``name`` (``noilc`` or ``fit``) for every N; return the table."""
    runs = []
    for n in SWEEP_SAMPLES:
        progress(f'{name} sweep: N = {n} (fresh process)')
        runs.append(run_child([name, '--samples', n] + extra))
    growth = []
    for a, b in zip(runs, runs[1:]):
        per_a = a['seconds'] / a['samples']
        per_b = b['seconds'] / b['samples']
        growth.append({'from': a['samples'], 'to': b['samples'],
                       'seconds_ratio': b['seconds'] / a['seconds'],
                       'seconds_per_sample_ratio': per_b / per_a})
    for g in growth:
        progress(f'{name} sweep: {g["from"]} -> {g["to"]} samples: time x '
                 f'{g["seconds_ratio"]:.2f}, time per sample x '
                 f'{g["seconds_per_sample_ratio"]:.2f} (1.0 = linear)')
    table = [{k: run[k] for k in _KEYS if k in run} for run in runs]
    for row in table:
        progress(f'{name} sweep: ' + ', '.join(f'{k} {v:.4g}' for k, v in row.items()))
    return {'benchmark': f'{name}_sweep', 'runs': table, 'growth': growth, **machine()}
