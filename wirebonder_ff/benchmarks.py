"""
Benchmarks of the performance targets of DESIGN.md section 5, run on demand.

``python -m wirebonder_ff.benchmarks SUBCOMMAND ...`` (also the ``benchmarks``
executable). Every subcommand prints human-readable progress lines and, as the
very last line of stdout, one JSON object with its figures:

``noilc --samples N [--repeats R] [--sweep]``
    NOILC updates of N samples with the solver the learner builds for the default
    configuration (nominal ``SP_hat``, gains, ``ilc.*``, the task's settle as end
    window), on random but smooth signals: ``samples``, ``setup_seconds``,
    ``first_update_seconds``, ``seconds`` (median of the repeats after the first),
    ``peak_rss_mb``, the bytes the update allocates per sample
    (``update_alloc_bytes_per_sample``, from tracemalloc) and, for N <= 4000,
    ``max_rel_error_vs_lifted`` against the dense lifted solution.
``fit --samples N [--grid P] [--sweep]``
    The control-relevant Wiener fit (:func:`~wirebonder_ff.core.wiener.fit_wiener`)
    on synthetic data (the training task repeated to N samples, the true Wiener
    feedforward plus filtered noise): ``samples``, ``seconds``, ``cost`` and
    ``grid_cost_ratio``, the fit's cost over the best cost of a dense
    (phi, theta2) grid at the fit's theta1 (a global P x P grid over the fit's
    search range, then a zoom around its best point); <= 1 means no grid point
    beats the fit.
``loop --mode lockstep --seconds S [--bringup] [--monitoring on|off|both]``
    ``raw_round_trip_hz`` of a plain rclpy ping-pong between two processes (the
    servo topics' message type and QoS, single-threaded executors), ``loop_hz`` of
    the real node set (three processes from the install tree, trials of the default
    task, samples over the controller's ``wall_seconds``), their ``ratio``. Bursts
    of the ping-pong alternate with the node set's trials in rounds of about 2 s,
    so both are measured under the same machine load; with ``--bringup`` also the
    one-process ``bringup`` (``bringup_loop_hz``), with ``--monitoring both`` also
    ``monitoring.publish`` false (``loop_hz_monitoring_off``).
``loop --mode realtime --rate HZ --seconds S [--trials]``
    The node set in realtime mode at HZ (the controller regulating, or running
    trials back to back): ``samples``, ``deadline_miss_fraction`` (the plant's
    missed samples: late or overrun, each sample once), ``period_jitter_us_p50/p99/
    max`` and ``latency_us_p99`` from the plant's ``diagnostics`` (differences of
    two snapshots, so start-up is excluded), and the round-trip times of the raw
    ping-pong with the realtime QoS for comparison.

``--sweep`` (noilc, fit) runs N = 1e4, 1e5, 1e6, each in a fresh process, and
reports how the time per sample grows. Every result carries
``other_processes_cpu_cores``, the CPU the rest of the machine used meanwhile
(the figures are only comparable on a quiet machine). Every process that talks
DDS runs with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` on a domain id of its
own (reserved with the lock files of the test harness, so runs never see each
other), and every process a benchmark starts is ended again by its process
group, also on errors and on SIGTERM. Benchmarks are never timed assertions of
the test suite.
"""

import argparse
import contextlib
import json
import math
import os
from pathlib import Path
import resource
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
import tracemalloc

import numpy as np
from scipy.signal import butter, sosfilt

from .ros_domains import reserved_domain

__all__ = ['smooth_signal', 'lifted_noilc', 'bench_noilc', 'fit_data', 'bench_fit',
           'bench_lockstep', 'bench_realtime', 'main']

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = REPO_ROOT / 'config' / 'wirebonder_ff.yaml'
INSTALL_PREFIX = REPO_ROOT / 'install' / 'wirebonder_ff'
SWEEP_SAMPLES = (10_000, 100_000, 1_000_000)
LIFTED_MAX_SAMPLES = 4000
NODES = ('plant_simulator', 'controller', 'ilc_learner')

# Domain ids are reserved with the same lock files as test/ros_harness.py uses.


def _progress(text):
    print(text, flush=True)


def _emit(result):
    print(json.dumps(result, default=_json_default), flush=True)


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


def _finite(value):
    """Return a float, or None for inf / NaN (JSON has neither)."""
    value = float(value)
    return value if math.isfinite(value) else None


def _cpu_snapshot():
    """Busy CPU seconds of the machine and of this process with its ended children."""
    busy = None
    try:
        with open('/proc/stat', encoding='ascii') as handle:
            fields = [int(v) for v in handle.readline().split()[1:]]
        # user nice system idle iowait irq softirq steal ...: all but idle and iowait
        busy = (sum(fields[:8]) - fields[3] - fields[4]) / os.sysconf('SC_CLK_TCK')
    except (OSError, ValueError, IndexError):
        pass
    own = 0.0
    for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN):
        usage = resource.getrusage(who)
        own += usage.ru_utime + usage.ru_stime
    return time.monotonic(), busy, own


_START = _cpu_snapshot()


def _machine(start=None):
    """
    Describe the machine during the run: cores, load, and how busy other processes were.

    ``other_processes_cpu_cores`` is the CPU time the whole machine spent minus what
    this process and the processes it started (once ended) spent, per wall second:
    0 on a quiet machine, up to the number of cores when others compete for it.
    """
    wall0, busy0, own0 = start or _START
    wall1, busy1, own1 = _cpu_snapshot()
    out = {'cpu_count': os.cpu_count(), 'load_average_1min': round(os.getloadavg()[0], 2)}
    if busy0 is not None and busy1 is not None and wall1 > wall0:
        out['other_processes_cpu_cores'] = round(
            max((busy1 - busy0) - (own1 - own0), 0.0) / (wall1 - wall0), 2)
    return out


# -- memory --------------------------------------------------------------------------
def _status_mb(key):
    """``VmRSS`` / ``VmHWM`` of this process from /proc [MiB], or None."""
    try:
        with open('/proc/self/status', encoding='ascii') as handle:
            for line in handle:
                if line.startswith(key + ':'):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def _peak_rss_mb():
    """Peak resident set size of this process [MiB] (VmHWM, else ru_maxrss)."""
    peak = _status_mb('VmHWM')
    if peak is None:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return peak


def _reset_peak_rss():
    """Reset the peak RSS to the current RSS (Linux clear_refs 5); return success."""
    try:
        with open('/proc/self/clear_refs', 'w', encoding='ascii') as handle:
            handle.write('5')
        return True
    except OSError:
        return False


# -- NOILC ---------------------------------------------------------------------------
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


def _markov_parameters(sp, n):
    """``h_0 = D``, ``h_k = C A^(k-1) B`` of the state space of SP_hat."""
    h = np.empty(n)
    h[0] = sp.d[0, 0]
    x = sp.b[:, 0].copy()
    c = sp.c[0]
    for k in range(1, n):
        h[k] = c @ x
        x = sp.a @ x
    return h


def lifted_noilc(solver, error, feedforward):
    """
    Solve the NOILC update densely in lifted form (the oracle; small N only).

    ``f = argmin we ||b - G f||^2 + wf f^T W f`` with ``b = e + G f_j``, G the lower
    triangular Toeplitz matrix of the Markov parameters of the solver's SP_hat and
    ``W = diag(w)``, ``w = 1`` except over the last ``end_samples`` samples, where
    it is the solver's ``window_weights()`` (``end_weight``, ramped in), exactly as
    the solver defines the weights. In the scaled form
    ``(Gs^T Gs + lam W) f = Gs^T bs`` (``Gs = G / sigma``, ``bs = b / sigma``,
    ``lam = wf / (we sigma^2)``), solved by Cholesky with two steps of iterative
    refinement on the residual of the stacked least-squares problem
    ``[Gs; sqrt(lam W)] f = [bs; 0]`` (corrected semi-normal equations: as accurate
    as a QR solution, about 1e-12 relative here, at a fraction of its time).

    Parameters
    ----------
    solver : wirebonder_ff.core.noilc.NoilcSolver
        The solver whose problem is solved.
    error, feedforward : numpy.ndarray
        e_j [m] and f_j [A], shape ``(N,)``.

    Returns
    -------
    numpy.ndarray
        f_{j+1} [A].

    """
    from scipy.linalg import cho_factor, cho_solve, toeplitz

    e = np.asarray(error, dtype=float)
    f_j = np.asarray(feedforward, dtype=float)
    n = e.size
    h = _markov_parameters(solver.sp, n)
    g = toeplitz(h, np.zeros(n))
    sigma = solver.sp.gain_scale
    w = np.ones(n)
    if solver.end_samples:
        window = solver.window_weights() if hasattr(solver, 'window_weights') else \
            np.full(solver.end_samples, solver.end_weight)
        w[max(n - window.size, 0):] = window[max(window.size - n, 0):]
    lam = solver.wf / (solver.we * sigma ** 2)
    gs = g / sigma
    bs = (e + g @ f_j) / sigma
    factor = cho_factor(gs.T @ gs + np.diag(lam * w))
    f = cho_solve(factor, gs.T @ bs)
    for _ in range(2):
        f += cho_solve(factor, gs.T @ (bs - gs @ f) - lam * w * f)
    return f


def _noilc_solver(config_path):
    """Build the NOILC solver the learner builds for the configuration's task and loop."""
    from .core.config import load_config
    from .core.learning import FeedforwardLearner

    cfg = load_config(config_path)
    learner_cfg = cfg['ilc_learner']
    learner = FeedforwardLearner(cfg.nominal_model, learner_cfg['ilc.wf_relative'],
                                 learner_cfg['ilc.we'])
    ts = cfg.nominal_model.sample_time
    _, solver = learner.model(ts, cfg.gains, cfg.task.settle_samples(ts))
    return solver


def bench_noilc(samples, repeats=5, config_path=DEFAULT_CONFIG, seed=0, lifted=None):
    """
    Time and size one NOILC update of ``samples`` samples (see the module docstring).

    The solver is the one the learner builds (:meth:`FeedforwardLearner.model`).
    ``setup_seconds`` is its construction, ``first_update_seconds`` the first update
    of this length (which may finish precomputations of the solver), ``seconds`` the
    median of ``repeats`` further updates, as every later trial of a NOILC run costs.

    Parameters
    ----------
    samples : int
        Trial length N.
    repeats : int
        Timed repeats of ``solver.update`` after the first (the median is reported).
    config_path : str or pathlib.Path
        Configuration (nominal model, gains, ``ilc.*``, task settle).
    seed : int
        Seed of the test signals.
    lifted : bool, optional
        Compare with the lifted oracle (default: when N <= 4000).

    Returns
    -------
    dict
        The figures.

    """
    samples = int(samples)
    if samples < 2:
        raise ValueError('--samples must be >= 2')
    repeats = max(int(repeats), 1)
    lifted = samples <= LIFTED_MAX_SAMPLES if lifted is None else lifted
    start_rss = _status_mb('VmRSS')
    t0 = time.perf_counter()
    solver = _noilc_solver(config_path)
    setup = time.perf_counter() - t0
    setup_peak = _peak_rss_mb()
    _progress(f'noilc: solver built in {setup:.3f} s (end window {solver.end_samples} '
              f'samples, wf_relative {solver.wf_relative:g}, spectral radius of the '
              f'optimal loop {solver.spectral_radius:.8f})')
    rng = np.random.default_rng(seed)
    ts = solver.sp.sample_time
    e = smooth_signal(samples, rng, 1e-6, ts, 40.0)   # m
    f_j = smooth_signal(samples, rng, 1.0, ts, 20.0)  # A
    t0 = time.perf_counter()
    result = solver.update(e, f_j)
    first = time.perf_counter() - t0
    _progress(f'noilc: first update of {samples} samples: {first:.4f} s (time-varying end '
              f'transient of {result.transient} samples)')
    baseline = _status_mb('VmRSS')
    reset = _reset_peak_rss()
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        result = solver.update(e, f_j)
        times.append(time.perf_counter() - t0)
        _progress(f'noilc: update {i + 1}/{repeats}: {times[-1]:.4f} s')
    update_peak = _peak_rss_mb()
    # The heap keeps what was freed before, so RSS hardly moves for small N: the bytes
    # the update allocates (numpy reports its buffers to tracemalloc) show O(N) directly.
    tracemalloc.start()
    tracemalloc.reset_peak()
    solver.update(e, f_j)
    traced_peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    out = {'benchmark': 'noilc', 'samples': samples,
           'seconds': statistics.median(times), 'seconds_min': min(times),
           'repeats': len(times), 'setup_seconds': setup, 'first_update_seconds': first,
           'transient_samples': int(result.transient),
           'peak_rss_mb': max(setup_peak, update_peak, _peak_rss_mb()),
           'start_rss_mb': start_rss,
           'update_alloc_peak_mb': traced_peak / 2 ** 20,
           'update_alloc_bytes_per_sample': traced_peak / samples}
    if reset and baseline is not None:
        increment = max(update_peak - baseline, 0.0)
        out.update(update_baseline_rss_mb=baseline, update_peak_rss_mb=update_peak,
                   update_rss_increment_mb=increment)
    if lifted:
        t0 = time.perf_counter()
        oracle = lifted_noilc(solver, e, f_j)
        scale = float(np.max(np.abs(oracle))) or 1.0
        err = float(np.max(np.abs(result.f - oracle))) / scale
        out['max_rel_error_vs_lifted'] = err
        _progress(f'noilc: lifted oracle ({samples} x {samples}, '
                  f'{time.perf_counter() - t0:.2f} s): max relative error {err:.3g}')
    out.update(_machine())
    _progress(f'noilc: {samples} samples: {out["seconds"]:.4f} s per update (median of '
              f'{len(times)}; first {first:.4f} s), peak RSS {out["peak_rss_mb"]:.1f} MiB, '
              f'update allocates {out["update_alloc_bytes_per_sample"]:.0f} B/sample')
    return out


# -- fit -----------------------------------------------------------------------------
def fit_data(config, samples, seed=1, noise_std=0.02, noise_cutoff_hz=200.0):
    """
    Make fit data: the training task repeated to N samples, its Wiener feedforward.

    The default training task (``task.*`` of the controller) is repeated as often as
    it fits into N samples and the rest is padded with the rest position. The target
    is the Wiener feedforward of the simulated truth (``theta = [d/Kf, m/Kf]``,
    ``phi = i_max``) plus white noise through a 2nd-order low-pass, as the noise a
    learned f_NOILC carries.

    Parameters
    ----------
    config : wirebonder_ff.core.config.Config
        Configuration (truth, task, servo rate).
    samples : int
        N.
    seed : int
        Seed of the noise.
    noise_std : float
        Standard deviation of the noise [A].
    noise_cutoff_hz : float
        Cut-off of its low-pass [Hz].

    Returns
    -------
    r : numpy.ndarray
        Reference [m].
    f_target : numpy.ndarray
        f_NOILC stand-in [A].
    truth : dict
        ``theta`` and ``phi`` of the truth.

    """
    from .core.reference import task_reference
    from .core.wiener import feedforward_basis, wiener_feedforward

    samples = int(samples)
    plant = config.plant
    ts = plant.sample_time
    one = task_reference(config.task, ts)
    r = np.zeros(samples)
    reps = samples // one.size
    if reps:
        r[:reps * one.size] = np.tile(one, reps)
    else:
        r[:] = one[:samples]
    theta = np.array([plant.damping / plant.motor_constant, plant.mass / plant.motor_constant])
    f_true, _ = wiener_feedforward(theta, plant.i_max, feedforward_basis(r, ts))
    rng = np.random.default_rng(seed)
    sos = butter(2, min(noise_cutoff_hz, 0.45 / ts), fs=1.0 / ts, output='sos')
    noise = sosfilt(sos, rng.standard_normal(samples))
    noise *= noise_std / (float(np.std(noise)) or 1.0)
    return r, f_true + noise, {'theta': theta.tolist(), 'phi': float(plant.i_max)}


def _landscape(sp, f_target, r, theta1, phis, theta2s, threads=2, max_elements=500_000):
    """
    ``cost_landscape`` in small blocks on a small thread pool (sosfilt releases the GIL).

    Blocks of about ``max_elements`` values keep the temporaries in cache and off the
    page-fault path: 2 to 5 times faster than whole-grid arrays here.
    """
    from concurrent.futures import ThreadPoolExecutor

    from .core.wiener import cost_landscape

    phis = np.asarray(phis, dtype=float)
    theta2s = np.asarray(theta2s, dtype=float)
    step = max(1, min(len(theta2s), max_elements // max(r.size, 1)))
    jobs = [(i, j) for i in range(len(phis)) for j in range(0, len(theta2s), step)]
    out = np.empty((len(phis), len(theta2s)))

    def run(job):
        i, j = job
        out[i, j:j + step] = cost_landscape(sp, f_target, r, theta1, phis[i:i + 1],
                                            theta2s[j:j + step])[0]

    with ThreadPoolExecutor(max_workers=max(int(threads), 1)) as pool:
        list(pool.map(run, jobs))
    return out


def _grid_check(sp, f_target, r, fit, grid, zoom, threads):
    """Best cost of a global and a zoomed dense grid at the fit's theta1."""
    from .core.wiener import fit_linear

    peak = float(np.max(np.abs(f_target)))
    theta1 = float(fit.theta[0])
    lin_theta2 = float(fit_linear(sp, f_target, r).theta[1])
    phis = peak * np.geomspace(0.6, 60.0, grid)
    theta2s = lin_theta2 * np.linspace(0.5, 1.5, grid)
    t0 = time.perf_counter()
    costs = _landscape(sp, f_target, r, theta1, phis, theta2s, threads)
    i, j = np.unravel_index(int(np.argmin(costs)), costs.shape)
    _progress(f'fit: global grid {grid} x {grid} (phi {phis[0]:.3g} .. {phis[-1]:.3g} A, '
              f'theta2 {theta2s[0]:.4g} .. {theta2s[-1]:.4g}) in '
              f'{time.perf_counter() - t0:.1f} s: best {costs[i, j]:.6g} m^2 at phi '
              f'{phis[i]:.5g}, theta2 {theta2s[j]:.6g}')
    best = (float(costs[i, j]), float(phis[i]), float(theta2s[j]))
    if zoom:
        lo_i, hi_i = max(i - 2, 0), min(i + 2, grid - 1)
        lo_j, hi_j = max(j - 2, 0), min(j + 2, grid - 1)
        zphis = np.geomspace(phis[lo_i], phis[hi_i], zoom)
        zthetas = np.linspace(theta2s[lo_j], theta2s[hi_j], zoom)
        t0 = time.perf_counter()
        zcosts = _landscape(sp, f_target, r, theta1, zphis, zthetas, threads)
        zi, zj = np.unravel_index(int(np.argmin(zcosts)), zcosts.shape)
        _progress(f'fit: zoom grid {zoom} x {zoom} around it in '
                  f'{time.perf_counter() - t0:.1f} s: best {zcosts[zi, zj]:.6g} m^2 at phi '
                  f'{zphis[zi]:.5g}, theta2 {zthetas[zj]:.6g}')
        if zcosts[zi, zj] < best[0]:
            best = (float(zcosts[zi, zj]), float(zphis[zi]), float(zthetas[zj]))
    # The fit's own point, evaluated exactly as the grid is.
    ours = float(_landscape(sp, f_target, r, theta1, [fit.phi], [fit.theta[1]], 1)[0, 0])
    return {'grid_cost_ratio': ours / best[0], 'grid_best_cost': best[0],
            'grid_best_phi': best[1], 'grid_best_theta2': best[2],
            'cost_on_grid_evaluation': ours, 'grid_points': [grid, zoom]}


def bench_fit(samples, grid=200, zoom=51, repeats=1, config_path=DEFAULT_CONFIG, seed=1,
              threads=2):
    """
    Time the control-relevant fit on N samples and check it against a dense grid.

    Parameters
    ----------
    samples : int
        N.
    grid : int
        Points per axis of the global (phi, theta2) grid; 0 skips the grid check.
    zoom : int
        Points per axis of the zoomed grid around the global grid's best point.
    repeats : int
        Timed repeats of the fit (the median is reported).
    config_path : str or pathlib.Path
        Configuration.
    seed : int
        Seed of the noise.
    threads : int
        Threads evaluating the grid.

    Returns
    -------
    dict
        The figures.

    """
    from .core.config import load_config
    from .core.sensitivity import ProcessSensitivity
    from .core.wiener import fit_wiener

    samples = int(samples)
    if samples < 100:
        raise ValueError('--samples must be >= 100')
    cfg = load_config(config_path)
    sp = ProcessSensitivity.from_models(cfg.nominal_model, cfg.gains)
    r, f_target, truth = fit_data(cfg, samples, seed)
    grid_points = cfg['ilc_learner']['fit.grid_points']
    _progress(f'fit: {samples} samples (the training task repeated), truth theta '
              f'[{truth["theta"][0]:.6g}, {truth["theta"][1]:.6g}], phi {truth["phi"]:g} A, '
              f'global search of '
              f'{grid_points} phi values')
    times = []
    fit = None
    for i in range(max(int(repeats), 1)):
        t0 = time.perf_counter()
        fit = fit_wiener(sp, f_target, r, grid_points=grid_points)
        times.append(time.perf_counter() - t0)
        _progress(f'fit: run {i + 1}/{repeats}: {times[-1]:.3f} s, theta '
                  f'[{fit.theta[0]:.6g}, {fit.theta[1]:.6g}], phi {fit.phi:.6g} A, cost '
                  f'{fit.cost:.6g} m^2')
    out = {'benchmark': 'fit', 'samples': samples, 'seconds': statistics.median(times),
           'repeats': len(times), 'cost': fit.cost,
           'theta': [float(v) for v in fit.theta], 'phi': _finite(fit.phi),
           'truth': truth, 'clipped': fit.clipped}
    if grid:
        out.update(_grid_check(sp, f_target, r, fit, int(grid), int(zoom), threads))
        _progress(f'fit: grid_cost_ratio {out["grid_cost_ratio"]:.8f} (<= 1 means no grid '
                  'point is better than the fit)')
    out.update(_machine())
    return out


# -- sweeps --------------------------------------------------------------------------
def _run_child(argv, timeout=3600.0):
    """Run ``python -m wirebonder_ff.benchmarks ARGV`` in a fresh process; return its JSON."""
    cmd = [sys.executable, '-m', 'wirebonder_ff.benchmarks'] + [str(a) for a in argv]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=str(REPO_ROOT), start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    finally:
        _end_group(proc)
    lines = out.strip().splitlines()
    for line in lines[:-1]:
        _progress('  ' + line)
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f'{" ".join(cmd)} failed ({proc.returncode}):\n{out}\n{err}')
    return json.loads(lines[-1])


def _sweep(name, extra):
    runs = []
    for n in SWEEP_SAMPLES:
        _progress(f'{name} sweep: N = {n} (fresh process)')
        runs.append(_run_child([name, '--samples', n] + extra))
    growth = []
    for a, b in zip(runs, runs[1:]):
        per_a = a['seconds'] / a['samples']
        per_b = b['seconds'] / b['samples']
        growth.append({'from': a['samples'], 'to': b['samples'],
                       'seconds_ratio': b['seconds'] / a['seconds'],
                       'seconds_per_sample_ratio': per_b / per_a})
    for g in growth:
        _progress(f'{name} sweep: {g["from"]} -> {g["to"]} samples: time x '
                  f'{g["seconds_ratio"]:.2f}, time per sample x '
                  f'{g["seconds_per_sample_ratio"]:.2f} (1.0 = linear)')
    keys = ('samples', 'seconds', 'setup_seconds', 'first_update_seconds', 'peak_rss_mb',
            'update_rss_increment_mb', 'update_alloc_peak_mb', 'update_alloc_bytes_per_sample',
            'transient_samples', 'cost', 'grid_cost_ratio')
    table = [{k: run[k] for k in keys if k in run} for run in runs]
    for row in table:
        _progress(f'{name} sweep: ' + ', '.join(f'{k} {v:.4g}' for k, v in row.items()))
    return {'benchmark': f'{name}_sweep', 'runs': table, 'growth': growth, **_machine()}


# -- processes and DDS ---------------------------------------------------------------
def _end_group(proc, grace=(5.0, 3.0)):
    """End a process this module started, and its group: SIGINT, SIGTERM, SIGKILL."""
    for sig, wait in ((signal.SIGINT, grace[0]), (signal.SIGTERM, grace[1]),
                      (signal.SIGKILL, 5.0)):
        if proc.poll() is not None:
            break
        try:
            os.killpg(proc.pid, sig)
        except (ProcessLookupError, PermissionError):
            break
        try:
            proc.wait(timeout=wait)
        except subprocess.TimeoutExpired:
            pass
    try:  # children the leader left behind in its group
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=5.0)


def _process_cpu_seconds(pid):
    """User + system CPU seconds of a running process (from /proc), or None."""
    try:
        with open(f'/proc/{pid}/stat', encoding='ascii') as handle:
            fields = handle.read().rsplit(')', 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')
    except (OSError, ValueError, IndexError):
        return None


class _Processes:
    """Processes started in their own sessions, ended by process group on exit."""

    def __init__(self, env, log_dir):
        self.env = env
        self.log_dir = Path(log_dir)
        self.procs = []

    def start(self, cmd, name, stdout=None):
        """Start ``cmd``; its output goes to ``log_dir/name.log`` unless ``stdout``."""
        log = open(self.log_dir / f'{name}.log', 'wb')
        try:
            proc = subprocess.Popen([str(c) for c in cmd], env=self.env, cwd=str(REPO_ROOT),
                                    stdin=subprocess.DEVNULL,
                                    stdout=log if stdout is None else stdout,
                                    stderr=log if stdout is None else subprocess.STDOUT,
                                    start_new_session=True)
        finally:
            log.close()
        proc.bench_name = name
        self.procs.append(proc)
        return proc

    def log(self, name, tail=3000):
        """Return the end of a process's log."""
        path = self.log_dir / f'{name}.log'
        return path.read_text(errors='replace')[-tail:] if path.exists() else ''

    def check_running(self):
        """Raise RuntimeError if a started process has exited."""
        for proc in self.procs:
            if proc.poll() is not None:
                raise RuntimeError(f'{proc.bench_name} exited ({proc.returncode}):\n'
                                   f'{self.log(proc.bench_name)}')

    def cpu_seconds(self):
        """Return ``{name: CPU seconds so far}`` of the running processes."""
        return {p.bench_name: _process_cpu_seconds(p.pid) for p in self.procs
                if p.poll() is None}

    def stop(self):
        """End every process (all get SIGINT first, then each is ended for good)."""
        for proc in self.procs:
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(proc.pid, signal.SIGINT)
        for proc in self.procs:
            _end_group(proc)
        self.procs = []


def _domain():
    """Reserve a ROS domain id for a ``with`` block (see :mod:`wirebonder_ff.ros_domains`)."""
    return reserved_domain()


def _ros_env(domain_id):
    """Environment for a DDS process: loopback discovery, this domain, AMENT paths."""
    from .node_driver import ros_environment

    base = dict(os.environ)
    base.pop('ROS_LOCALHOST_ONLY', None)
    base.pop('ROS_STATIC_PEERS', None)
    base['ROS_DOMAIN_ID'] = str(int(domain_id))
    env = ros_environment(base)
    paths = [p for p in env['AMENT_PREFIX_PATH'].split(os.pathsep) if p]
    if INSTALL_PREFIX.exists() and str(INSTALL_PREFIX) not in paths:
        paths.insert(0, str(INSTALL_PREFIX))
    env['AMENT_PREFIX_PATH'] = os.pathsep.join(paths)
    env['RCUTILS_COLORIZED_OUTPUT'] = '0'
    return env


class _RosPhase:
    """
    One measurement on a private domain: child processes and this process's rclpy node.

    While open, ``os.environ`` holds the DDS variables of the domain (rcl reads them at
    init); they are restored on exit, and every child process is ended by its group.
    """

    _KEYS = ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_DOMAIN_ID', 'AMENT_PREFIX_PATH',
             'ROS_LOCALHOST_ONLY', 'ROS_STATIC_PEERS', 'ROS_LOG_DIR')

    def __init__(self, name):
        self.name = name

    def __enter__(self):
        self._stack = contextlib.ExitStack()
        try:
            self.domain_id = self._stack.enter_context(_domain())
            self.env = _ros_env(self.domain_id)
            self.log_dir = Path(tempfile.mkdtemp(prefix=f'wbff_bench_{self.name}_'))
            self._stack.callback(shutil.rmtree, self.log_dir, True)
            self.env['ROS_LOG_DIR'] = str(self.log_dir / 'ros_log')
            saved = {k: os.environ.get(k) for k in self._KEYS}
            self._stack.callback(_restore_environ, saved)
            for k in self._KEYS:
                if k in self.env:
                    os.environ[k] = self.env[k]
                else:
                    os.environ.pop(k, None)
            self.procs = _Processes(self.env, self.log_dir)
            self._stack.callback(self.procs.stop)
            self.node = None
            self.context = None
        except BaseException:
            self._stack.close()
            raise
        return self

    def start_ros(self):
        """Initialise this process's rclpy context and node on the domain."""
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        self.context = Context()
        rclpy.init(context=self.context, domain_id=self.domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        self._stack.callback(self.context.try_shutdown)
        self.node = rclpy.create_node(f'benchmarks_{self.name}', context=self.context)
        self._stack.callback(self.node.destroy_node)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stack.callback(self.executor.shutdown, 1.0)
        return self.node

    def spin_until(self, predicate, timeout, what):
        """Spin until ``predicate()``; raise TimeoutError naming ``what`` if it does not."""
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                raise TimeoutError(f'{what}: nothing within {timeout:g} s{self._logs()}')
            self.procs.check_running()
            self.executor.spin_once(timeout_sec=0.05)

    def _logs(self):
        return ''.join(f'\n--- {p.bench_name} ---\n{self.procs.log(p.bench_name)}'
                       for p in self.procs.procs)

    def __exit__(self, *exc):
        self._stack.close()
        return False


def _restore_environ(saved):
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def _node_command(executable, params_file):
    exe = INSTALL_PREFIX / 'lib' / 'wirebonder_ff' / executable
    if os.access(exe, os.X_OK):
        cmd = [str(exe)]
    else:
        module = 'nodes.' + executable if executable != 'reproduce' else executable
        cmd = [sys.executable, '-m', f'wirebonder_ff.{module}']
    return cmd + ['--ros-args', '--params-file', str(params_file)]


def _write_params(path, config_path, plant=None, controller=None, learner=None):
    """Write the configuration with overrides as a ROS params file (3 nodes)."""
    import yaml

    from .core.config import config_from_dict

    with open(config_path, encoding='utf-8') as handle:
        data = yaml.safe_load(handle)
    data = {k: v for k, v in data.items() if k in NODES}
    for node, extra in zip(NODES, (plant, controller, learner)):
        params = data.setdefault(node, {'ros__parameters': {}})['ros__parameters']
        params.update(extra or {})
    config_from_dict(data, str(path))  # refuse what the nodes would refuse
    Path(path).write_text(yaml.safe_dump(data, sort_keys=False), encoding='utf-8')
    return path


# -- loop: raw ping-pong -------------------------------------------------------------
def _pingpong_main(args):
    """
    Run one side of the raw rclpy ping-pong (hidden subcommand ``_pingpong``).

    ``echo`` answers every ``encoder`` sample with a ``current_command`` of the same
    stamp. ``drive`` publishes sample k, waits for its answer, publishes k + 1; it
    measures bursts of ``--seconds`` (after ``--warmup``) and prints one JSON line
    per burst: one burst, or with ``--commands`` one per ``run SECONDS`` line read
    from stdin (until ``quit`` or end of input), so bursts can alternate with other
    measurements while the processes stay matched.
    """
    import rclpy
    from rclpy.executors import (ExternalShutdownException, MultiThreadedExecutor,
                                 SingleThreadedExecutor)
    from sensor_msgs.msg import JointState

    from .nodes.messages import ns_to_stamp, servo_qos, stamp_to_ns

    rclpy.init()
    node = rclpy.create_node(f'pingpong_{args.role}')
    qos = servo_qos(args.qos)
    if args.priority:
        from .nodes.executors import realtime_scheduling
        realtime_scheduling(node, args.priority)
    state = {'k': 0, 'sent': 0.0, 'first': None, 'start': None, 'k0': 0, 'end': 0.0,
             'seconds': args.seconds}
    # Stamps of the samples: the rate's period when periodic, else 0.5 ms apart.
    period_ns = int(round(1e9 / args.rate)) if args.rate > 0 else 500_000
    msg = JointState()
    msg.name = ['x']
    if args.role == 'echo':
        pub = node.create_publisher(JointState, 'current_command', qos)

        def on_encoder(sample):
            msg.header.stamp = sample.header.stamp
            msg.effort = [sample.position[0] if len(sample.position) else 0.0]
            pub.publish(msg)

        node.create_subscription(JointState, 'encoder', on_encoder, qos)
    else:
        pub = node.create_publisher(JointState, 'encoder', qos)

        def send():
            ns_to_stamp(msg.header.stamp, state['k'] * period_ns)
            msg.position = [1e-9 * state['k']]
            pub.publish(msg)
            state['sent'] = time.monotonic()

        def on_command(reply):
            if state['end'] is not None or \
                    stamp_to_ns(reply.header.stamp) != state['k'] * period_ns:
                return
            now = time.monotonic()
            state['k'] += 1
            if state['start'] is not None:
                rtts.append(now - state['sent'])
            if state['first'] is None:
                state['first'] = now
            elif state['start'] is None and now - state['first'] >= args.warmup:
                state['start'], state['k0'] = now, state['k']
            elif state['start'] is not None and now - state['start'] >= state['seconds']:
                state['end'] = now
                return
            send()

        def resend():  # start when matched; repeat a sample whose answer got lost
            if state['end'] is None and pub.get_subscription_count() > 0 and \
                    sub.get_publisher_count() > 0 and time.monotonic() - state['sent'] > 0.2:
                send()

        sub = node.create_subscription(JointState, 'current_command', on_command, qos)
        node.create_timer(0.05, resend)
    # The executor last: the events executor only sees entities that exist when added.
    if args.executor == 'events':
        from rclpy.experimental import EventsExecutor
        executor = EventsExecutor()
    elif args.executor == 'multi':
        executor = MultiThreadedExecutor(num_threads=4)
    else:
        executor = SingleThreadedExecutor()
    executor.add_node(node)

    rtts = []

    def burst(seconds):
        state.update(first=None, start=None, end=None, seconds=seconds, sent=0.0)
        rtts.clear()
        deadline = time.monotonic() + seconds + args.warmup + 60.0
        while state['end'] is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
        if state['end'] is None:
            return {'error': 'no round trips'}
        trips = state['k'] - state['k0']
        span = state['end'] - state['start']
        out = {'round_trips': trips, 'seconds': span, 'round_trip_hz': trips / span}
        if rtts:
            us = np.asarray(rtts) * 1e6
            out.update(rtt_us_p50=float(np.percentile(us, 50)),
                       rtt_us_p99=float(np.percentile(us, 99)), rtt_us_max=float(us.max()))
        return out

    def periodic(seconds):
        # Like the plant: sleep to an absolute deadline, take the newest answer, send k.
        from .nodes.executors import take
        period = 1.0 / args.rate
        n = int(round(seconds / period))
        late = overruns = missed = 0
        while pub.get_subscription_count() == 0 or sub.get_publisher_count() == 0:
            executor.spin_once(timeout_sec=0.05)
        executor.remove_node(node)  # take() only from here on
        due = time.monotonic() + args.warmup
        first = int(args.warmup / period)
        for k in range(first + n + 1):
            now = time.monotonic()
            if due > now:
                time.sleep(due - now)
                now = time.monotonic()
            answer, got = None, take(sub)
            while got is not None:
                answer, got = got, take(sub)
            if k > first:
                over = now - due > 0.5 * period
                behind = answer is None or stamp_to_ns(answer.header.stamp) != (k - 1) * period_ns
                overruns += over
                late += behind
                missed += over or behind
            ns_to_stamp(msg.header.stamp, k * period_ns)
            msg.position = [0.0]
            pub.publish(msg)
            due += period
        executor.add_node(node)
        return {'samples': n, 'late_fraction': late / n, 'overrun_fraction': overruns / n,
                'miss_fraction': missed / n,
                'round_trips': n, 'seconds': n * period, 'round_trip_hz': args.rate}

    try:
        if args.role == 'drive' and args.rate > 0:
            result = periodic(args.seconds)
            print(json.dumps(result), flush=True)
            return 0
        if args.role == 'echo':
            while rclpy.ok():  # spin_once: the events executor's spin() ignores SIGINT
                executor.spin_once(timeout_sec=0.1)
            return 0
        if not args.commands:
            result = burst(args.seconds)
            print(json.dumps(result), flush=True)
            return 0 if 'error' not in result else 1
        for line in sys.stdin:
            words = line.split()
            if not words or words[0] == 'quit':
                break
            print(json.dumps(burst(float(words[1]))), flush=True)
        return 0
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


def _last_json(text):
    """Return the last line of ``text`` that is a JSON object, or an empty dict."""
    for line in reversed(text.strip().splitlines()):
        if line.startswith('{'):
            try:
                return json.loads(line)
            except json.JSONDecodeError:
                continue
    return {}


class _RawPingPong:
    """
    The raw ping-pong, two plain rclpy processes on a domain of their own.

    :meth:`burst` measures the round trip rate for some seconds and returns it, so
    raw bursts can alternate with the node set in the same run.
    """

    def __init__(self, phase, executor='single', qos='lockstep'):
        base = [sys.executable, '-m', 'wirebonder_ff.benchmarks', '_pingpong',
                '--executor', executor, '--qos', qos]
        self.phase = phase
        phase.procs.start(base + ['--role', 'echo'], 'echo')
        self.drive = subprocess.Popen(
            [str(c) for c in base + ['--role', 'drive', '--commands', '--warmup', 0.2]],
            env=phase.env, cwd=str(REPO_ROOT), stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL, text=True, start_new_session=True)
        self.drive.bench_name = 'drive'
        phase.procs.procs.append(self.drive)
        self.bursts = []

    def burst(self, seconds, record=True):
        """Measure for ``seconds``; return round trips per second."""
        self.drive.stdin.write(f'run {seconds}\n')
        self.drive.stdin.flush()
        line = self.drive.stdout.readline()  # the drive gives up after 60 s itself
        result = _last_json(line)
        if 'round_trip_hz' not in result:
            raise RuntimeError(f'the raw ping-pong failed: {line!r}{self.phase._logs()}')
        if record:
            self.bursts.append((result['round_trips'], result['seconds']))
        self.last = result
        return result['round_trip_hz']

    def rate(self, bursts=None):
        """Round trips per second over the recorded bursts (or the given ones)."""
        bursts = self.bursts if bursts is None else bursts
        return sum(n for n, _ in bursts) / sum(s for _, s in bursts)


def _raw_round_trip(seconds, executor='single', qos='lockstep'):
    """Measure the round trips per second of a plain rclpy ping-pong of two processes."""
    with _RosPhase('raw') as phase:
        raw = _RawPingPong(phase, executor, qos)
        raw.burst(0.5, record=False)
        raw.burst(seconds)
        return raw.last


def _raw_periodic(rate, seconds, priority):
    """
    Measure the floor of the realtime loop: plain rclpy, periodic, same QoS and scheduling.

    A ``drive`` process publishes sample k on absolute deadlines at ``rate`` (like
    the plant: sleep, take the newest answer, publish), an ``echo`` process
    answers from a plain executor callback. Returns the fraction of samples whose
    answer was not back by the next deadline (``late_fraction``) and of wake-ups
    more than half a period late (``overrun_fraction``).
    """
    base = [sys.executable, '-m', 'wirebonder_ff.benchmarks', '_pingpong', '--qos', 'realtime',
            '--priority', str(priority)]
    with _RosPhase('raw_periodic') as phase:
        phase.procs.start(base + ['--role', 'echo'], 'echo')
        drive = subprocess.Popen(
            [str(c) for c in base + ['--role', 'drive', '--rate', rate, '--seconds', seconds,
                                     '--warmup', 1.0]],
            env=phase.env, cwd=str(REPO_ROOT), stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL, text=True, start_new_session=True)
        drive.bench_name = 'drive'
        phase.procs.procs.append(drive)
        out, _ = drive.communicate(timeout=seconds + 120.0)
        result = _last_json(out)
        if 'late_fraction' not in result:
            raise RuntimeError(f'the periodic raw ping-pong failed: {out!r}{phase._logs()}')
        return result


# -- loop: the node set --------------------------------------------------------------
class _LockstepNodeSet:
    """The node set in lockstep mode; :meth:`run_for` runs trials and counts samples."""

    def __init__(self, phase, executables, config_path, monitoring):
        from std_msgs.msg import Float64MultiArray
        from std_srvs.srv import Trigger

        from .nodes.messages import record_from_message, record_qos

        self.phase = phase
        self.label = '+'.join(executables)
        params = _write_params(phase.log_dir / 'params.yaml', config_path,
                               plant={'mode': 'lockstep'},
                               controller={'mode': 'lockstep',
                                           'monitoring.publish': bool(monitoring)},
                               learner={'state_dir': str(phase.log_dir / 'state')})
        for exe in executables:
            phase.procs.start(_node_command(exe, params), exe)
        node = phase.start_ros()
        self.records = {}

        def on_record(msg):
            rec = record_from_message(msg)
            self.records[rec.meta.get('trial_id')] = rec

        node.create_subscription(Float64MultiArray, 'trial/record', on_record, record_qos())
        self._trigger = Trigger
        self.start = node.create_client(Trigger, 'controller/start_trial')
        phase.spin_until(self.start.service_is_ready, 60.0,
                         f'{self.label}: controller/start_trial')
        self.trials = []

    def trial(self):
        """Run one trial; return ``(samples, wall_seconds)`` as the controller measured."""
        import yaml

        future = self.start.call_async(self._trigger.Request())
        self.phase.spin_until(future.done, 30.0, f'{self.label}: start_trial')
        resp = future.result()
        info = yaml.safe_load(resp.message) if resp.message else {}
        if not resp.success:
            raise RuntimeError(f'{self.label}: start_trial refused: {info}')
        tid = info['trial_id']
        self.phase.spin_until(lambda: tid in self.records, 60.0 + 10.0 * info['duration_s'],
                              f'{self.label}: trial {tid} record')
        rec = self.records.pop(tid)
        return int(rec.meta['samples']), float(rec.meta['wall_seconds'])

    def run_for(self, seconds):
        """Run trials until their wall time adds up to ``seconds``; return the rate."""
        done = []
        while not done or sum(w for _, w in done) < seconds:
            done.append(self.trial())
        self.trials.extend(done)
        return sum(n for n, _ in done) / sum(w for _, w in done)


def bench_lockstep(seconds, bringup=False, monitoring='both', config_path=DEFAULT_CONFIG):
    """
    Measure the lockstep loop through topics against the raw rclpy round trip.

    The raw ping-pong (two plain rclpy processes, JointState both ways, the QoS of
    ``servo_qos('lockstep')``, single-threaded executors) stays up for the whole run;
    for every node-set variant, bursts of raw round trips alternate with trials of
    the node set (rounds of about 2 s each), so that both see the same machine load.
    A variant's ratio is its samples per second over the raw rate of the bursts
    interleaved with it.

    Parameters
    ----------
    seconds : float
        Measured time of each variant, and of the raw bursts beside it [s].
    bringup : bool
        Also measure the one-process ``bringup``.
    monitoring : {'on', 'off', 'both'}
        ``monitoring.publish`` settings of the controller to measure; ``loop_hz`` is
        the first of them (``on``, the default configuration, for ``both``).
    config_path : str or pathlib.Path
        Configuration (task, gains, plant).

    Returns
    -------
    dict
        The figures.

    """
    settings = {'on': [True], 'off': [False], 'both': [True, False]}[monitoring]
    rounds = max(2, int(round(seconds / 2.0)))
    chunk = seconds / rounds
    out = {'benchmark': 'loop', 'mode': 'lockstep', 'seconds': float(seconds),
           'rounds': rounds, 'monitoring': settings[0]}
    variants = [('', NODES, mon) for mon in settings]
    if bringup:
        variants += [('bringup_', ('bringup',), mon) for mon in settings]
    with _RosPhase('raw') as raw_phase:
        raw = _RawPingPong(raw_phase)
        _progress('loop lockstep: raw rclpy ping-pong up (2 processes, JointState, lockstep '
                  f'QoS, single-threaded executors): {raw.burst(0.5, record=False):.1f} Hz')
        for prefix, exes, mon in variants:
            suffix = '' if mon == settings[0] else f'_monitoring_{"on" if mon else "off"}'
            _progress(f'loop lockstep: {" + ".join(exes)}, monitoring.publish '
                      f'{str(mon).lower()}: {rounds} rounds of {chunk:.3g} s raw, '
                      f'{chunk:.3g} s of trials')
            with _RosPhase('lockstep') as phase:
                nodes = _LockstepNodeSet(phase, exes, config_path, mon)
                nodes.trial()  # warm-up, not counted
                first = len(raw.bursts)
                cpu, raw_cpu = {}, {}
                for i in range(rounds):
                    cpu0, t0 = raw_phase.procs.cpu_seconds(), time.monotonic()
                    raw_hz = raw.burst(chunk)
                    for name, cores in _cpu_cores(cpu0, raw_phase.procs.cpu_seconds(),
                                                  time.monotonic() - t0).items():
                        raw_cpu.setdefault(name, []).append(cores)
                    cpu0, t0 = phase.procs.cpu_seconds(), time.monotonic()
                    loop_hz = nodes.run_for(chunk)
                    for name, cores in _cpu_cores(cpu0, phase.procs.cpu_seconds(),
                                                  time.monotonic() - t0).items():
                        cpu.setdefault(name, []).append(cores)
                    _progress(f'loop lockstep:   round {i + 1}: raw {raw_hz:.1f} Hz, loop '
                              f'{loop_hz:.1f} Hz ({loop_hz / raw_hz:.3f})')
            samples = sum(n for n, _ in nodes.trials)
            wall = sum(w for _, w in nodes.trials)
            loop_hz = samples / wall
            raw_hz = raw.rate(raw.bursts[first:])
            out[f'{prefix}loop_hz{suffix}'] = loop_hz
            out[f'{prefix}raw_round_trip_hz{suffix}'] = raw_hz
            out[f'{prefix}ratio{suffix}'] = loop_hz / raw_hz
            out[f'{prefix}trials{suffix}'] = len(nodes.trials)
            out[f'{prefix}process_cpu_cores{suffix}'] = {
                name: round(statistics.mean(v), 3) for name, v in cpu.items()}
            out[f'{prefix}raw_rtt_us_p99{suffix}'] = raw.last.get('rtt_us_p99')
            out[f'{prefix}raw_process_cpu_cores{suffix}'] = {
                name: round(statistics.mean(v), 3) for name, v in raw_cpu.items()}
            _progress(f'loop lockstep: {loop_hz:.1f} samples/s over {len(nodes.trials)} trials '
                      f'({samples} samples in {wall:.2f} s), raw beside it {raw_hz:.1f} Hz, '
                      f'ratio {loop_hz / raw_hz:.3f}')
    out['raw_round_trip_hz_all'] = raw.rate()
    out.update(_machine())
    _progress(f'loop lockstep: ratio {out["ratio"]:.3f} (loop {out["loop_hz"]:.1f} Hz / raw '
              f'{out["raw_round_trip_hz"]:.1f} Hz; target >= 0.7)')
    return out


def _diagnostics_of(msg, prefix):
    """Return the key/values of the status whose name starts with ``prefix``, or None."""
    for status in msg.status:
        if status.name.startswith(prefix):
            values = {}
            for kv in status.values:
                try:
                    values[kv.key] = float(kv.value)
                except ValueError:
                    values[kv.key] = kv.value
            values['_received'] = time.monotonic()
            return values
    return None


def _cpu_cores(before, after, seconds):
    """CPU cores each process used between two :meth:`_Processes.cpu_seconds` snapshots."""
    return {name: round((after[name] - before[name]) / seconds, 3) for name in before
            if before[name] is not None and after.get(name) is not None and seconds > 0}


def bench_realtime(rate, seconds, trials=False, config_path=DEFAULT_CONFIG, warmup=2.0):
    """
    Measure deadline misses and jitter of the realtime loop (plant, controller, learner).

    Parameters
    ----------
    rate : float
        Servo rate of plant and controller [Hz].
    seconds : float
        Measured window [s].
    trials : bool
        Run trials back to back during the window (else the controller regulates).
    config_path : str or pathlib.Path
        Configuration.
    warmup : float
        Time after the controller is up before the window starts [s].

    Returns
    -------
    dict
        The figures.

    """
    from diagnostic_msgs.msg import DiagnosticArray
    from std_srvs.srv import Trigger

    from .core.config import load_config

    period = load_config(config_path)['plant_simulator']['diagnostics_period']
    raw_seconds = min(float(seconds), 5.0)
    _progress(f'loop realtime: raw rclpy ping-pong with the realtime QoS (best effort, '
              f'depth 1), {raw_seconds:g} s, for the round-trip times plain rclpy gets here')
    raw = _raw_round_trip(raw_seconds, qos='realtime')
    rtt = [raw.get(f'rtt_us_{q}', math.nan) for q in ('p50', 'p99', 'max')]
    _progress(f'loop realtime: raw round trip {raw["round_trip_hz"]:.1f} Hz, RTT p50 '
              f'{rtt[0]:.0f} us, p99 {rtt[1]:.0f} us, max {rtt[2]:.0f} us (period '
              f'{1e6 / rate:.0f} us)')
    priority = load_config(config_path)['plant_simulator']['realtime_priority']
    floor = _raw_periodic(rate, raw_seconds, priority)
    _progress(f'loop realtime: floor, plain rclpy periodic at {rate:g} Hz with the same QoS '
              f'and scheduling (SCHED_FIFO {priority}, 0 = off), {raw_seconds:g} s: '
              f'{floor["miss_fraction"]:.4f} missed ({floor["late_fraction"]:.4f} late, '
              f'{floor["overrun_fraction"]:.4f} overruns)')
    with _RosPhase('realtime') as phase:
        params = _write_params(phase.log_dir / 'params.yaml', config_path,
                               plant={'mode': 'realtime', 'servo_rate_hz': float(rate)},
                               controller={'mode': 'realtime', 'servo_rate_hz': float(rate)},
                               learner={'state_dir': str(phase.log_dir / 'state')})
        _progress(f'loop realtime: {", ".join(NODES)} at {rate:g} Hz, {seconds:g} s window'
                  f'{" with trials" if trials else " (controller regulating)"}')
        for exe in NODES:
            phase.procs.start(_node_command(exe, params), exe)
        node = phase.start_ros()
        latest = {}

        def on_diag(msg):
            for key, prefix in (('plant', 'plant_simulator'), ('controller', 'controller')):
                values = _diagnostics_of(msg, prefix)
                if values is not None:
                    latest[key] = values

        node.create_subscription(DiagnosticArray, 'diagnostics', on_diag, 10)
        start = node.create_client(Trigger, 'controller/start_trial')
        phase.spin_until(start.service_is_ready, 60.0, 'controller/start_trial')
        t_up = time.monotonic()
        phase.spin_until(lambda: time.monotonic() - t_up >= warmup and 'plant' in latest
                         and latest['plant']['_received'] > t_up + warmup, warmup + 30.0,
                         'plant diagnostics')
        first = latest['plant']
        cpu0 = phase.procs.cpu_seconds()
        _progress(f'loop realtime: window starts at plant sample {first["sample"]:.0f}')
        # With --trials: one trial after the other (the next starts when the record of
        # the last has come back), so the calls themselves do not load the controller.
        trial = {'future': None, 'running': None, 'retry': 0.0, 'started': 0, 'done': 0}
        records = {}
        if trials:
            from std_msgs.msg import Float64MultiArray

            from .nodes.messages import record_from_message, record_qos

            def on_record(msg):
                meta = record_from_message(msg).meta
                records[meta.get('trial_id')] = meta

            node.create_subscription(Float64MultiArray, 'trial/record', on_record, record_qos())

        def run_trials():
            import yaml

            future = trial['future']
            if future is not None:
                if not future.done():
                    return
                resp = future.result()
                trial['future'] = None
                if resp.success:
                    trial['running'] = yaml.safe_load(resp.message)['trial_id']
                    trial['started'] += 1
                else:
                    trial['retry'] = time.monotonic() + 0.1
            if trial['running'] is not None:
                if trial['running'] not in records:
                    return
                trial['running'] = None
                trial['done'] += 1
            if time.monotonic() >= trial['retry']:
                trial['future'] = start.call_async(Trigger.Request())

        def window_done():
            if trials:
                run_trials()
            plant = latest['plant']
            return plant['_received'] - first['_received'] >= seconds - 0.25 * period

        phase.spin_until(window_done, seconds + 30.0, 'plant diagnostics')
        last = latest['plant']
        cpu1 = phase.procs.cpu_seconds()
        ctrl = latest.get('controller', {})
    samples = int(last['sample'] - first['sample'])
    late = int(last['late_samples'] - first['late_samples'])
    overruns = int(last['deadline_misses'] - first['deadline_misses'])
    # missed_samples counts a sample once when it is late and overran; a plant
    # without it gives late + overruns (a sample may count twice).
    if 'missed_samples' in last and 'missed_samples' in first:
        missed = int(last['missed_samples'] - first['missed_samples'])
    else:
        missed = late + overruns
    out = {'benchmark': 'loop', 'mode': 'realtime', 'rate_hz': float(rate),
           'seconds': float(seconds), 'samples': samples,
           'window_seconds': last['_received'] - first['_received'],
           'late_samples': late, 'deadline_misses': overruns, 'missed_samples': missed,
           'deadline_miss_fraction': missed / max(samples, 1),
           'late_fraction': late / max(samples, 1),
           'overrun_fraction': overruns / max(samples, 1),
           # deadlines the plant skips when it resynchronises are in no count
           'skipped_deadlines': max(int(round((last['_received'] - first['_received'])
                                              * rate)) - samples, 0),
           'period_jitter_us_p50': last.get('jitter_us_p50'),
           'period_jitter_us_p99': last.get('jitter_us_p99'),
           'period_jitter_us_max': last.get('jitter_us_max'),
           'latency_us_p99': last.get('latency_us_p99'),
           'jitter_window_samples': int(min(last['sample'], 8192)),
           'plant_rate_hz': last.get('rate_hz'), 'controller_rate_hz': ctrl.get('rate_hz'),
           'controller_jitter_us_p99': ctrl.get('jitter_us_p99'),
           'trials_started': trial['started'], 'trials_done': trial['done'],
           'trials_aborted': sum(bool(m.get('aborted')) for m in records.values()),
           'trial_lost_samples': sum(int(m.get('lost', 0)) for m in records.values()),
           'process_cpu_cores': _cpu_cores(cpu0, cpu1, last['_received'] - first['_received']),
           'raw_round_trip_hz': raw['round_trip_hz'],
           'raw_rtt_us_p50': raw.get('rtt_us_p50'), 'raw_rtt_us_p99': raw.get('rtt_us_p99'),
           'raw_rtt_us_max': raw.get('rtt_us_max'),
           'scheduling': last.get('scheduling'),
           'floor_late_fraction': floor['late_fraction'],
           'floor_overrun_fraction': floor['overrun_fraction'],
           'floor_miss_fraction': floor['miss_fraction']}
    out.update(_machine())
    _progress(f'loop realtime: {samples} samples, {missed} missed ({late} late, {overruns} '
              f'overruns): {out["deadline_miss_fraction"]:.5f} (target <= 0.005), '
              f'{out["trials_done"]} trials; period jitter p50 '
              f'{out["period_jitter_us_p50"]} us, p99 {out["period_jitter_us_p99"]} us, max '
              f'{out["period_jitter_us_max"]} us; latency p99 {out["latency_us_p99"]} us')
    return out


# -- command line --------------------------------------------------------------------
def _parser():
    parser = argparse.ArgumentParser(
        prog='benchmarks', description='Benchmarks of the performance targets (DESIGN.md '
        'section 5). Progress lines first; the last line of stdout is one JSON object.')
    sub = parser.add_subparsers(dest='command', required=True, metavar='{noilc,fit,loop}')
    p = sub.add_parser('noilc', help='NOILC update time, memory and exactness')
    p.add_argument('--samples', type=int, default=1_000_000, help='trial length N')
    p.add_argument('--repeats', type=int, default=5, help='timed updates (median)')
    p.add_argument('--sweep', action='store_true', help='N = 1e4, 1e5, 1e6 and growth')
    p.add_argument('--lifted', choices=('auto', 'yes', 'no'), default='auto',
                   help=f'compare with the lifted oracle (auto: N <= {LIFTED_MAX_SAMPLES})')
    p.add_argument('--config', default=str(DEFAULT_CONFIG), help='configuration YAML')
    p = sub.add_parser('fit', help='Wiener fit time and optimum against a dense grid')
    p.add_argument('--samples', type=int, default=100_000, help='data length N')
    p.add_argument('--grid', type=int, default=None,
                   help='points per axis of the dense grid check (default 200; 0 = skip; '
                   'the sweep skips it unless given)')
    p.add_argument('--zoom', type=int, default=51, help='points per axis of the zoom grid')
    p.add_argument('--repeats', type=int, default=1, help='timed fits (median)')
    p.add_argument('--threads', type=int, default=2, help='threads for the grid')
    p.add_argument('--sweep', action='store_true', help='N = 1e4, 1e5, 1e6 and growth')
    p.add_argument('--config', default=str(DEFAULT_CONFIG), help='configuration YAML')
    p = sub.add_parser('loop', help='servo loop through the node set (DDS, loopback)')
    p.add_argument('--mode', choices=('lockstep', 'realtime'), required=True)
    p.add_argument('--seconds', type=float, default=10.0, help='measured time [s]')
    p.add_argument('--rate', type=float, default=1000.0, help='realtime servo rate [Hz]')
    p.add_argument('--bringup', action='store_true',
                   help='lockstep: also the one-process bringup')
    p.add_argument('--monitoring', choices=('on', 'off', 'both'), default='both',
                   help='lockstep: monitoring.publish settings to measure')
    p.add_argument('--trials', action='store_true',
                   help='realtime: run trials during the window')
    p.add_argument('--config', default=str(DEFAULT_CONFIG), help='configuration YAML')
    p = sub.add_parser('_pingpong')
    p.add_argument('--role', choices=('echo', 'drive'), required=True)
    p.add_argument('--seconds', type=float, default=5.0)
    p.add_argument('--warmup', type=float, default=0.5)
    p.add_argument('--executor', choices=('single', 'multi', 'events'), default='single')
    p.add_argument('--commands', action='store_true',
                   help='drive: measure one burst per "run SECONDS" line on stdin')
    p.add_argument('--qos', choices=('lockstep', 'realtime'), default='lockstep')
    p.add_argument('--rate', type=float, default=0.0,
                   help='drive: publish periodically at this rate [Hz] (0 = free running)')
    p.add_argument('--priority', type=int, default=0, help='SCHED_FIFO priority (0 = off)')
    return parser


def main(argv=None):
    """
    Run one benchmark from the command line.

    Parameters
    ----------
    argv : list of str, optional
        Arguments (default ``sys.argv[1:]``).

    Returns
    -------
    int
        Exit code: 0 on success, 1 if the benchmark failed, 2 on bad arguments.

    """
    args = _parser().parse_args(argv)
    # SIGTERM unwinds like Ctrl-C, so the processes a benchmark started are ended.
    try:
        previous = signal.signal(signal.SIGTERM, _terminate)
    except ValueError:  # not the main thread: leave the handlers alone
        previous = _terminate
    try:
        if args.command == '_pingpong':
            return _pingpong_main(args)
        if args.command == 'noilc':
            if args.sweep:
                result = _sweep('noilc', ['--repeats', args.repeats, '--config', args.config])
            else:
                lifted = {'auto': None, 'yes': True, 'no': False}[args.lifted]
                result = bench_noilc(args.samples, args.repeats, args.config, lifted=lifted)
        elif args.command == 'fit':
            if args.sweep:
                extra = ['--grid', args.grid or 0, '--zoom', args.zoom, '--repeats',
                         args.repeats, '--threads', args.threads, '--config', args.config]
                result = _sweep('fit', extra)
            else:
                grid = 200 if args.grid is None else args.grid
                result = bench_fit(args.samples, grid, args.zoom, args.repeats, args.config,
                                   threads=args.threads)
        elif args.mode == 'lockstep':
            result = bench_lockstep(args.seconds, args.bringup, args.monitoring, args.config)
        else:
            result = bench_realtime(args.rate, args.seconds, args.trials, args.config)
    except (RuntimeError, TimeoutError, ValueError, OSError) as err:
        print(f'benchmarks: error: {err}', file=sys.stderr, flush=True)
        _emit({'benchmark': args.command, 'error': str(err)})
        return 1
    finally:
        if previous is not _terminate:
            signal.signal(signal.SIGTERM, previous)
    _emit(result)
    return 0


def _terminate(signum, frame):
    raise KeyboardInterrupt(f'signal {signum}')


if __name__ == '__main__':
    raise SystemExit(main())
