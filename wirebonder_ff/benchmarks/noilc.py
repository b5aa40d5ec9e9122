"""
The NOILC benchmark: time, memory and exactness of one update of N samples.

The solver is the one the learner builds for the configuration (nominal ``SP_hat``,
gains, ``ilc.*``, the task's settle as end window); the signals are random but
smooth. For N <= :data:`LIFTED_MAX_SAMPLES` the update is compared with the dense
lifted solution of :func:`wirebonder_ff.oracles.lifted_noilc`.
"""

import statistics
import time
import tracemalloc

import numpy as np
from scipy.signal import butter, sosfilt

from .common import DEFAULT_CONFIG, machine, peak_rss_mb, progress, reset_peak_rss, status_mb
from ..oracles import lifted_noilc

__all__ = ['LIFTED_MAX_SAMPLES', 'smooth_signal', 'noilc_solver', 'bench_noilc']

LIFTED_MAX_SAMPLES = 4000
"""Largest N compared with the dense lifted oracle by default (O(N^2) memory)."""


def smooth_signal(n, rng, scale, sample_time, cutoff_hz=50.0):
    """
    Return a random but smooth test signal: low-pass filtered white noise.

    Parameters
    ----------
    n : int
        Samples.
    rng : numpy.random.Generator
        Random source.
    scale : float
        Standard deviation of the result (its unit is the caller's).
    sample_time : float
        Ts [s].
    cutoff_hz : float
        Cut-off of the 4th-order Butterworth low-pass [Hz].

    Returns
    -------
    numpy.ndarray
        Shape ``(n,)``.

    """
    sos = butter(4, cutoff_hz, fs=1.0 / sample_time, output='sos')
    x = sosfilt(sos, rng.standard_normal(n))
    std = float(np.std(x)) or 1.0
    return x * (scale / std)


def noilc_solver(config_path):
    """Build the NOILC solver the learner builds for the configuration's task and loop."""
    from ..core.config import load_config
    from ..core.learning import FeedforwardLearner

    cfg = load_config(config_path)
    learner_cfg = cfg['ilc_learner']
    learner = FeedforwardLearner(nominal_model=cfg.nominal_model,
                                 wf_relative=learner_cfg['ilc.wf_relative'],
                                 we=learner_cfg['ilc.we'])
    ts = cfg.nominal_model.sample_time
    _, solver = learner.model(ts, cfg.gains, cfg.task.settle_samples(ts),
                              cfg['controller']['servo.delay_samples'])
    return solver


def _timed_updates(solver, e, f_j, repeats):
    """Time ``repeats`` updates; return the times, the last result and the RSS figures."""
    baseline = status_mb('VmRSS')
    reset = reset_peak_rss()
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        result = solver.update(e, f_j)
        times.append(time.perf_counter() - t0)
        progress(f'noilc: update {i + 1}/{repeats}: {times[-1]:.4f} s')
    update_peak = peak_rss_mb()
    rss = {}
    if reset and baseline is not None:
        rss = {'update_baseline_rss_mb': baseline, 'update_peak_rss_mb': update_peak,
               'update_rss_increment_mb': max(update_peak - baseline, 0.0)}
    return times, result, update_peak, rss


def _allocated_peak(solver, e, f_j):
    """Return the peak bytes one update allocates (numpy reports to tracemalloc)."""
    # The heap keeps what was freed before, so RSS hardly moves for small N: the bytes
    # the update allocates show O(N) directly.
    tracemalloc.start()
    tracemalloc.reset_peak()
    solver.update(e, f_j)
    traced_peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return traced_peak


def _compare_lifted(solver, e, f_j, f):
    t0 = time.perf_counter()
    oracle = lifted_noilc(solver, e, f_j)
    scale = float(np.max(np.abs(oracle))) or 1.0
    err = float(np.max(np.abs(f - oracle))) / scale
    progress(f'noilc: lifted oracle ({e.size} x {e.size}, '
             f'{time.perf_counter() - t0:.2f} s): max relative error {err:.3g}')
    return err


def bench_noilc(samples, repeats=5, config_path=DEFAULT_CONFIG, seed=0, lifted=None):
    """
    Time and size one NOILC update of ``samples`` samples.

    The solver is the one the learner builds (:meth:`FeedforwardLearner.model`).
    ``setup_seconds`` is its construction, ``first_update_seconds`` the first update
    of this length (which may finish precomputations of the solver), ``seconds`` the
    median of ``repeats`` further updates, as every later trial of a NOILC run costs.
    ``lifted`` compares with the lifted oracle (default: when N <= 4000); ``seed``
    seeds the test signals. Returns the figures as a dict.
    """
    samples = int(samples)
    if samples < 2:
        raise ValueError('--samples must be >= 2')
    repeats = max(int(repeats), 1)
    lifted = samples <= LIFTED_MAX_SAMPLES if lifted is None else lifted
    start_rss = status_mb('VmRSS')
    t0 = time.perf_counter()
    solver = noilc_solver(config_path)
    setup = time.perf_counter() - t0
    setup_peak = peak_rss_mb()
    progress(f'noilc: solver built in {setup:.3f} s (end window {solver.end_samples} '
             f'samples, wf_relative {solver.wf_relative:g}, spectral radius of the '
             f'optimal loop {solver.spectral_radius:.8f})')
    rng = np.random.default_rng(seed)
    ts = solver.sp.sample_time
    e = smooth_signal(samples, rng, 1e-6, ts, 40.0)   # m
    f_j = smooth_signal(samples, rng, 1.0, ts, 20.0)  # A
    t0 = time.perf_counter()
    result = solver.update(e, f_j)
    first = time.perf_counter() - t0
    progress(f'noilc: first update of {samples} samples: {first:.4f} s (time-varying end '
             f'transient of {result.transient} samples)')
    times, result, update_peak, rss = _timed_updates(solver, e, f_j, repeats)
    traced_peak = _allocated_peak(solver, e, f_j)
    out = {'benchmark': 'noilc', 'samples': samples,
           'seconds': statistics.median(times), 'seconds_min': min(times),
           'repeats': len(times), 'setup_seconds': setup, 'first_update_seconds': first,
           'transient_samples': int(result.transient),
           'peak_rss_mb': max(setup_peak, update_peak, peak_rss_mb()),
           'start_rss_mb': start_rss,
           'update_alloc_peak_mb': traced_peak / 2 ** 20,
           'update_alloc_bytes_per_sample': traced_peak / samples, **rss}
    if lifted:
        out['max_rel_error_vs_lifted'] = _compare_lifted(solver, e, f_j, result.f)
    out.update(machine())
    progress(f'noilc: {samples} samples: {out["seconds"]:.4f} s per update (median of '
             f'{len(times)}; first {first:.4f} s), peak RSS {out["peak_rss_mb"]:.1f} MiB, '
             f'update allocates {out["update_alloc_bytes_per_sample"]:.0f} B/sample')
    return out
