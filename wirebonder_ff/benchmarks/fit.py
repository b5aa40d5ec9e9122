"""
The fit benchmark: the control-relevant Wiener fit on N samples against a dense grid.

The data is the training task repeated to N samples with the true Wiener feedforward
plus filtered noise as target; ``grid_cost_ratio`` is the fit's cost over the best
cost of a dense (phi, theta2) grid at the fit's theta1 (<= 1: no grid point beats
the fit).
"""

import statistics
import time

import numpy as np
from scipy.signal import butter, sosfilt

from .common import DEFAULT_CONFIG, finite, machine, progress

__all__ = ['fit_data', 'bench_fit']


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
    from ..core.bases import feedforward_basis
    from ..core.reference import task_reference
    from ..core.wiener import wiener_feedforward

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

    from ..core.wiener import cost_landscape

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
    from ..core.wiener import fit_linear

    peak = float(np.max(np.abs(f_target)))
    theta1 = float(fit.theta[0])
    lin_theta2 = float(fit_linear(sp, f_target, r).theta[1])
    phis = peak * np.geomspace(0.6, 60.0, grid)
    theta2s = lin_theta2 * np.linspace(0.5, 1.5, grid)
    t0 = time.perf_counter()
    costs = _landscape(sp, f_target, r, theta1, phis, theta2s, threads)
    i, j = np.unravel_index(int(np.argmin(costs)), costs.shape)
    progress(f'fit: global grid {grid} x {grid} (phi {phis[0]:.3g} .. {phis[-1]:.3g} A, '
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
        progress(f'fit: zoom grid {zoom} x {zoom} around it in '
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
    from ..core.config import load_config
    from ..core.sensitivity import ProcessSensitivity
    from ..core.wiener import fit_wiener

    samples = int(samples)
    if samples < 100:
        raise ValueError('--samples must be >= 100')
    cfg = load_config(config_path)
    sp = ProcessSensitivity.from_models(cfg.nominal_model, cfg.gains,
                                        cfg['controller']['servo.delay_samples'])
    r, f_target, truth = fit_data(cfg, samples, seed)
    grid_points = cfg['ilc_learner']['fit.grid_points']
    progress(f'fit: {samples} samples (the training task repeated), truth theta '
             f'[{truth["theta"][0]:.6g}, {truth["theta"][1]:.6g}], phi {truth["phi"]:g} A, '
             f'global search of '
             f'{grid_points} phi values')
    times = []
    fit = None
    for i in range(max(int(repeats), 1)):
        t0 = time.perf_counter()
        fit = fit_wiener(sp, f_target, r, grid_points=grid_points)
        times.append(time.perf_counter() - t0)
        progress(f'fit: run {i + 1}/{repeats}: {times[-1]:.3f} s, theta '
                 f'[{fit.theta[0]:.6g}, {fit.theta[1]:.6g}], phi {fit.phi:.6g} A, cost '
                 f'{fit.cost:.6g} m^2')
    out = {'benchmark': 'fit', 'samples': samples, 'seconds': statistics.median(times),
           'repeats': len(times), 'cost': fit.cost,
           'theta': [float(v) for v in fit.theta], 'phi': finite(fit.phi),
           'truth': truth, 'clipped': fit.clipped}
    if grid:
        out.update(_grid_check(sp, f_target, r, fit, int(grid), int(zoom), threads))
        progress(f'fit: grid_cost_ratio {out["grid_cost_ratio"]:.8f} (<= 1 means no grid '
                 'point is better than the fit)')
    out.update(machine())
    return out
