"""
Benchmarks of the performance targets of DESIGN.md section 5, run on demand.

``python -m wirebonder_ff.benchmarks SUBCOMMAND ...`` (also the ``benchmarks``
executable). Every subcommand prints human-readable progress lines and, as the
very last line of stdout, one JSON object with its figures:

``noilc --samples N [--repeats R] [--sweep]``
    One NOILC update (:class:`~wirebonder_ff.core.noilc.NoilcSolver`) of the
    default configuration's ``SP_hat`` on random but smooth signals of N samples:
    ``samples``, ``setup_seconds``, ``seconds`` (median of the repeats),
    ``peak_rss_mb`` and the memory of the update phase, and, for N <= 4000,
    ``max_rel_error_vs_lifted`` against the dense lifted solution.
``fit --samples N [--grid P] [--sweep]``
    The control-relevant Wiener fit (:func:`~wirebonder_ff.core.wiener.fit_wiener`)
    on synthetic data (the training task repeated to N samples, the true Wiener
    feedforward plus filtered noise): ``samples``, ``seconds``, ``cost`` and
    ``grid_cost_ratio``, the fit's cost over the best cost of a dense
    (phi, theta2) grid at the fit's theta1 (a global grid, then a zoom around its
    best point).
``loop --mode lockstep --seconds S [--bringup] [--monitoring on|off|both]``
    ``raw_round_trip_hz`` of a plain rclpy ping-pong between two processes (same
    message type and QoS as the servo topics, measured before and after the node
    set in the same run), ``loop_hz`` of the real node set (three processes from
    the install tree, trials of the default task, samples over the controller's
    ``wall_seconds``), their ``ratio``; with ``--bringup`` also the one-process
    ``bringup`` (``bringup_loop_hz``).
``loop --mode realtime --rate HZ --seconds S [--trials]``
    The node set in realtime mode at HZ: ``samples``, ``deadline_miss_fraction``,
    ``period_jitter_us_p50/p99/max`` and ``latency_us_p99`` from the plant's
    ``diagnostics`` (the difference of two snapshots, so start-up is excluded).

``--sweep`` (noilc, fit) runs N = 1e4, 1e5, 1e6, each in a fresh process, and
reports how the time per sample grows. Every process that talks DDS runs with
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` on a domain id of its own (reserved
like the test harness does, so runs never see each other), and every process a
benchmark starts is ended again by its process group, also on errors.
Benchmarks are never timed assertions of the test suite.
"""

import argparse
import contextlib
import fcntl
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

__all__ = ['smooth_signal', 'lifted_noilc', 'bench_noilc', 'fit_data', 'bench_fit',
           'bench_lockstep', 'bench_realtime', 'main']

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = REPO_ROOT / 'config' / 'wirebonder_ff.yaml'
INSTALL_PREFIX = REPO_ROOT / 'install' / 'wirebonder_ff'
SWEEP_SAMPLES = (10_000, 100_000, 1_000_000)
LIFTED_MAX_SAMPLES = 4000
NODES = ('plant_simulator', 'controller', 'ilc_learner')

# Domain ids are reserved with the same lock files as test/ros_harness.py uses.
_DOMAIN_MIN, _DOMAIN_MAX = 1, 101
_LOCK_DIR = Path(tempfile.gettempdir()) / 'wirebonder_ff_ros_domains'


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


def _machine():
    load = os.getloadavg()
    return {'cpu_count': os.cpu_count(), 'load_average_1min': round(load[0], 2)}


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
    ``W = diag(w)``, ``w = 1`` except ``end_weight`` over the last ``end_samples``
    samples, exactly as the solver defines the weights. In the scaled form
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
        w[max(n - solver.end_samples, 0):] = solver.end_weight
    lam = solver.wf / (solver.we * sigma ** 2)
    gs = g / sigma
    bs = (e + g @ f_j) / sigma
    factor = cho_factor(gs.T @ gs + np.diag(lam * w))
    f = cho_solve(factor, gs.T @ bs)
    for _ in range(2):
        f += cho_solve(factor, gs.T @ (bs - gs @ f) - lam * w * f)
    return f


def _noilc_solver(config_path):
    from .core.config import load_config
    from .core.noilc import NoilcSolver
    from .core.sensitivity import ProcessSensitivity

    cfg = load_config(config_path)
    sp = ProcessSensitivity.from_models(cfg.nominal_model, cfg.gains)
    learner = cfg['ilc_learner']
    end = cfg.task.settle_samples(sp.sample_time)
    return NoilcSolver(sp, learner['ilc.wf_relative'], learner['ilc.we'], end_samples=end)


def bench_noilc(samples, repeats=5, config_path=DEFAULT_CONFIG, seed=0, lifted=None):
    """
    Time and size one NOILC update of ``samples`` samples (see the module docstring).

    Parameters
    ----------
    samples : int
        Trial length N.
    repeats : int
        Timed repeats of ``solver.update`` (the median is reported), >= 1.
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
    lifted = samples <= LIFTED_MAX_SAMPLES if lifted is None else lifted
    start_rss = _status_mb('VmRSS')
    t0 = time.perf_counter()
    solver = _noilc_solver(config_path)
    setup = time.perf_counter() - t0
    setup_peak = _peak_rss_mb()
    _progress(f'noilc: setup {setup:.3f} s (stationary Riccati, end transient of '
              f'{solver.transient} samples, end_samples {solver.end_samples}, '
              f'wf_relative {solver.wf_relative:g})')
    rng = np.random.default_rng(seed)
    ts = solver.sp.sample_time
    e = smooth_signal(samples, rng, 1e-6, ts, 40.0)   # m
    f_j = smooth_signal(samples, rng, 1.0, ts, 20.0)  # A
    baseline = _status_mb('VmRSS')
    reset = _reset_peak_rss()
    times = []
    result = None
    for i in range(max(int(repeats), 1)):
        t0 = time.perf_counter()
        result = solver.update(e, f_j)
        times.append(time.perf_counter() - t0)
        _progress(f'noilc: update {i + 1}/{repeats} of {samples} samples: {times[-1]:.4f} s')
    update_peak = _peak_rss_mb()
    # The heap keeps what the setup freed, so RSS hardly moves for small N: the bytes
    # the update allocates (numpy reports its buffers to tracemalloc) show O(N) directly.
    tracemalloc.start()
    tracemalloc.reset_peak()
    solver.update(e, f_j)
    traced_peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    out = {'benchmark': 'noilc', 'samples': samples,
           'seconds': statistics.median(times), 'seconds_min': min(times),
           'repeats': len(times), 'setup_seconds': setup,
           'transient_samples': solver.transient,
           'peak_rss_mb': max(setup_peak, update_peak),
           'setup_peak_rss_mb': setup_peak,
           'start_rss_mb': start_rss,
           'update_alloc_peak_mb': traced_peak / 2 ** 20,
           'update_alloc_bytes_per_sample': traced_peak / samples}
    if reset and baseline is not None:
        increment = max(update_peak - baseline, 0.0)
        out.update(update_baseline_rss_mb=baseline, update_peak_rss_mb=update_peak,
                   update_rss_increment_mb=increment,
                   update_bytes_per_sample=increment * 2 ** 20 / samples)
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
              f'{len(times)}), peak RSS {out["peak_rss_mb"]:.1f} MiB')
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


def _landscape(sp, f_target, r, theta1, phis, theta2s, threads=2, max_elements=20_000_000):
    """``cost_landscape`` in blocks (bounded memory), blocks on a small thread pool."""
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
    keys = ('samples', 'seconds', 'setup_seconds', 'peak_rss_mb', 'update_rss_increment_mb',
            'update_alloc_peak_mb', 'update_alloc_bytes_per_sample', 'cost',
            'grid_cost_ratio')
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

    def stop(self):
        """End every process (all get SIGINT first, then each is ended for good)."""
        for proc in self.procs:
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(proc.pid, signal.SIGINT)
        for proc in self.procs:
            _end_group(proc)
        self.procs = []


@contextlib.contextmanager
def _domain():
    """Reserve a ROS domain id (flock, as the test harness does); release it on exit."""
    _LOCK_DIR.mkdir(parents=True, exist_ok=True)
    n_ids = _DOMAIN_MAX - _DOMAIN_MIN + 1
    start = (os.getpid() * 31 + int(time.monotonic() * 1000)) % n_ids
    avoid = os.environ.get('ROS_DOMAIN_ID', '')
    for i in range(n_ids):
        domain_id = _DOMAIN_MIN + (start + i) % n_ids
        if str(domain_id) == avoid:
            continue
        fd = os.open(str(_LOCK_DIR / f'{domain_id}.lock'), os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        try:
            yield domain_id
        finally:
            os.close(fd)
        return
    raise RuntimeError(f'all ROS domain ids {_DOMAIN_MIN}..{_DOMAIN_MAX} are in use')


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
             'ROS_LOCALHOST_ONLY', 'ROS_STATIC_PEERS')

    def __init__(self, name):
        self.name = name

    def __enter__(self):
        self._stack = contextlib.ExitStack()
        try:
            self.domain_id = self._stack.enter_context(_domain())
            self.env = _ros_env(self.domain_id)
            self.log_dir = Path(tempfile.mkdtemp(prefix=f'wbff_bench_{self.name}_'))
            self._stack.callback(shutil.rmtree, self.log_dir, True)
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
    """Hidden subcommand: one side of the raw rclpy ping-pong (``echo`` or ``drive``)."""
    import rclpy
    from rclpy.executors import (ExternalShutdownException, MultiThreadedExecutor,
                                 SingleThreadedExecutor)
    from sensor_msgs.msg import JointState

    from .nodes.common import ns_to_stamp, servo_qos, stamp_to_ns

    rclpy.init()
    node = rclpy.create_node(f'pingpong_{args.role}')
    qos = servo_qos(args.qos)
    state = {'k': 0, 'sent': 0.0, 'first': None, 'start': None, 'k0': 0, 'end': None}
    period_ns = 500_000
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
            if state['first'] is None:
                state['first'] = now
            elif state['start'] is None and now - state['first'] >= args.warmup:
                state['start'], state['k0'] = now, state['k']
            elif state['start'] is not None and now - state['start'] >= args.seconds:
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
    try:
        if args.role == 'echo':
            while rclpy.ok():  # spin_once: the events executor's spin() ignores SIGINT
                executor.spin_once(timeout_sec=0.1)
            return 0
        deadline = time.monotonic() + args.seconds + args.warmup + 60.0
        while state['end'] is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
        if state['end'] is None:
            print(json.dumps({'error': 'no round trips'}), flush=True)
            return 1
        trips = state['k'] - state['k0']
        seconds = state['end'] - state['start']
        print(json.dumps({'round_trips': trips, 'seconds': seconds,
                          'round_trip_hz': trips / seconds}), flush=True)
        return 0
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


def _raw_round_trip(seconds, executor='single', qos='lockstep'):
    """Measure the round trips per second of a plain rclpy ping-pong of two processes."""
    with _RosPhase('raw') as phase:
        base = [sys.executable, '-m', 'wirebonder_ff.benchmarks', '_pingpong',
                '--executor', executor, '--qos', qos]
        phase.procs.start(base + ['--role', 'echo'], 'echo')
        drive = phase.procs.start(base + ['--role', 'drive', '--seconds', seconds],
                                  'drive', stdout=subprocess.PIPE)
        try:
            out, _ = drive.communicate(timeout=seconds + 90.0)
        except subprocess.TimeoutExpired:
            raise RuntimeError(f'the ping-pong did not finish{phase._logs()}') from None
        text = (out or b'').decode(errors='replace')
        result = _last_json(text)
        if 'round_trip_hz' not in result:
            raise RuntimeError(f'the ping-pong failed: {text[-3000:]}{phase._logs()}')
        return result


def _last_json(text):
    """Return the last line of ``text`` that is a JSON object, or an empty dict."""
    for line in reversed(text.strip().splitlines()):
        if line.startswith('{'):
            try:
                return json.loads(line)
            except json.JSONDecodeError:
                continue
    return {}


# -- loop: the node set --------------------------------------------------------------
def _lockstep_node_set(executables, config_path, seconds, monitoring):
    """Measure the servo loop's samples per second over trials of the task (lockstep)."""
    from std_msgs.msg import Float64MultiArray
    from std_srvs.srv import Trigger
    import yaml

    from .nodes.common import record_qos
    from .nodes.controller import record_from_message

    label = '+'.join(executables)
    with _RosPhase('lockstep') as phase:
        params = _write_params(phase.log_dir / 'params.yaml', config_path,
                               plant={'mode': 'lockstep'},
                               controller={'mode': 'lockstep',
                                           'monitoring.publish': bool(monitoring)},
                               learner={'state_dir': str(phase.log_dir / 'state')})
        for exe in executables:
            phase.procs.start(_node_command(exe, params), exe)
        node = phase.start_ros()
        records = {}

        def on_record(msg):
            rec = record_from_message(msg)
            records[rec.meta.get('trial_id')] = rec

        node.create_subscription(Float64MultiArray, 'trial/record', on_record, record_qos())
        start = node.create_client(Trigger, 'controller/start_trial')
        phase.spin_until(start.service_is_ready, 60.0, f'{label}: controller/start_trial')
        trials = []
        t_phase = time.monotonic()
        while True:
            future = start.call_async(Trigger.Request())
            phase.spin_until(future.done, 30.0, f'{label}: start_trial')
            resp = future.result()
            info = yaml.safe_load(resp.message) if resp.message else {}
            if not resp.success:
                raise RuntimeError(f'{label}: start_trial refused: {info}')
            tid = info['trial_id']
            phase.spin_until(lambda: tid in records, 60.0 + 10.0 * info['duration_s'],
                             f'{label}: trial {tid} record')
            rec = records.pop(tid)
            trials.append((int(rec.meta['samples']), float(rec.meta['wall_seconds'])))
            measured = trials[1:] or trials
            if sum(w for _, w in trials[1:]) >= seconds or \
                    time.monotonic() - t_phase > 3.0 * seconds + 60.0:
                break
        samples = sum(n for n, _ in measured)
        wall = sum(w for _, w in measured)
        return {'loop_hz': samples / wall, 'trials': len(measured), 'samples': samples,
                'wall_seconds': wall}


def bench_lockstep(seconds, bringup=False, monitoring='both', config_path=DEFAULT_CONFIG):
    """
    Measure the lockstep loop through topics against the raw rclpy round trip.

    Parameters
    ----------
    seconds : float
        Measured time of each part [s].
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
    out = {'benchmark': 'loop', 'mode': 'lockstep', 'seconds': float(seconds)}
    raws = []
    _progress(f'loop lockstep: raw rclpy ping-pong (2 processes, JointState, lockstep QoS), '
              f'{seconds:g} s')
    raws.append(_raw_round_trip(seconds)['round_trip_hz'])
    _progress(f'loop lockstep: raw round trip {raws[-1]:.1f} Hz')
    sets = [('', NODES)] + ([('bringup_', ('bringup',))] if bringup else [])
    for prefix, exes in sets:
        for mon in settings:
            suffix = '' if mon == settings[0] else f'_monitoring_{"on" if mon else "off"}'
            _progress(f'loop lockstep: {" + ".join(exes)}, monitoring.publish '
                      f'{str(mon).lower()}, {seconds:g} s of trials')
            res = _lockstep_node_set(exes, config_path, seconds, mon)
            out[f'{prefix}loop_hz{suffix}'] = res['loop_hz']
            out[f'{prefix}trials{suffix}'] = res['trials']
            _progress(f'loop lockstep: {res["loop_hz"]:.1f} samples/s over {res["trials"]} '
                      f'trials ({res["samples"]} samples in {res["wall_seconds"]:.2f} s)')
    _progress(f'loop lockstep: raw rclpy ping-pong again, {seconds:g} s')
    raws.append(_raw_round_trip(seconds)['round_trip_hz'])
    _progress(f'loop lockstep: raw round trip {raws[-1]:.1f} Hz')
    raw = statistics.mean(raws)
    out['raw_round_trip_hz'] = raw
    out['raw_round_trip_hz_runs'] = raws
    out['monitoring'] = settings[0]
    for key in [k for k in out if 'loop_hz' in k]:
        out[key.replace('loop_hz', 'ratio')] = out[key] / raw
    out.update(_machine())
    _progress(f'loop lockstep: ratio {out["ratio"]:.3f} (loop {out["loop_hz"]:.1f} Hz / raw '
              f'{raw:.1f} Hz; target >= 0.7)')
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
        _progress(f'loop realtime: window starts at plant sample {first["sample"]:.0f}')
        pending = [None]
        n_trials = [0]

        def run_trials():
            future = pending[0]
            if future is None or future.done():
                if future is not None:
                    n_trials[0] += 1
                pending[0] = start.call_async(Trigger.Request())

        def window_done():
            if trials:
                run_trials()
            plant = latest['plant']
            return plant['_received'] - first['_received'] >= seconds - 0.25 * period

        phase.spin_until(window_done, seconds + 30.0, 'plant diagnostics')
        last = latest['plant']
        ctrl = latest.get('controller', {})
    samples = int(last['sample'] - first['sample'])
    late = int(last['late_samples'] - first['late_samples'])
    missed = int(last['deadline_misses'] - first['deadline_misses'])
    out = {'benchmark': 'loop', 'mode': 'realtime', 'rate_hz': float(rate),
           'seconds': float(seconds), 'samples': samples,
           'window_seconds': last['_received'] - first['_received'],
           'late_samples': late, 'deadline_misses': missed,
           'deadline_miss_fraction': (late + missed) / max(samples, 1),
           # A sample can be both late and missed (the plant counts each), and
           # deadlines the plant skips when it resynchronises are in neither count.
           'late_fraction': late / max(samples, 1),
           'skipped_deadlines': max(int(round((last['_received'] - first['_received'])
                                              * rate)) - samples, 0),
           'period_jitter_us_p50': last.get('jitter_us_p50'),
           'period_jitter_us_p99': last.get('jitter_us_p99'),
           'period_jitter_us_max': last.get('jitter_us_max'),
           'latency_us_p99': last.get('latency_us_p99'),
           'jitter_window_samples': int(min(last['sample'], 8192)),
           'plant_rate_hz': last.get('rate_hz'), 'controller_rate_hz': ctrl.get('rate_hz'),
           'controller_jitter_us_p99': ctrl.get('jitter_us_p99'),
           'trials': n_trials[0] if trials else 0}
    out.update(_machine())
    _progress(f'loop realtime: {samples} samples, {late} late + {missed} missed = '
              f'{out["deadline_miss_fraction"]:.5f} (target <= 0.005); period jitter p50 '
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
    p.add_argument('--qos', choices=('lockstep', 'realtime'), default='lockstep')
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
