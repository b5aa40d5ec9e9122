"""
The learning procedure of the paper, independent of how trials are run.

:class:`FeedforwardLearner` holds what has been learned (the NOILC signal, the
fitted parameters, the trial history) and runs NOILC, the control-relevant fit
and ILC-BF against a *trial backend*: any object with

- ``sample_time`` [s] and ``gains`` (PidGains of the controller),
- ``run(spec)`` returning a :class:`~wirebonder_ff.core.simulation.TrialRecord`
  of one trial of the backend's current task with feedforward ``spec``.

The offline core uses :class:`SimulationBackend`; the ``ilc_learner`` node uses
a backend that runs trials through the controller's services and topics.
"""

from dataclasses import replace
import math

import numpy as np

from .ilc_bf import IlcBfResult, run_ilc_bf
from .noilc import NoilcSolver
from .plant import HammersteinPlant
from .reference import task_reference
from .sensitivity import ProcessSensitivity
from .config import homing_from
from .simulation import ClosedLoop, FeedforwardSpec, ServoController
from .feedback import DiscreteFeedback
from .wiener import fit_linear, fit_wiener, WienerFit

__all__ = ['LearningError', 'FeedforwardLearner', 'SimulationBackend']


class LearningError(RuntimeError):
    """A learning step cannot run in the current state (the message says why)."""


class SimulationBackend:
    """
    Trials run by the core simulation (plant and controller in one process).

    Parameters
    ----------
    config : wirebonder_ff.core.config.Config
        Plant, controller and task.

    """

    def __init__(self, config):
        self.config = config
        self.sample_time = config.plant.sample_time
        self.gains = config.gains
        c = config['controller']
        feedback = DiscreteFeedback.from_gains(self.gains, self.sample_time)
        controller = ServoController(feedback, c['u_max'], c['error_limit'],
                                     homing=homing_from(c, self.sample_time))
        self.loop = ClosedLoop(HammersteinPlant(config.plant), controller, self.sample_time)
        self.set_task(config.task)

    def set_task(self, task):
        """Select the task of the next trials."""
        self.task = task
        self.reference = task_reference(task, self.sample_time)
        self.settle_samples = task.settle_samples(self.sample_time)

    def run(self, spec):
        """Run one trial of the current task with feedforward ``spec``."""
        rec = self.loop.run(self.reference, spec)
        rec.meta['task_id'] = self.task.task_id
        return rec


class FeedforwardLearner:
    """
    NOILC, the control-relevant Wiener fit and ILC-BF, with their state.

    Parameters
    ----------
    nominal_model : wirebonder_ff.core.plant.PlantParameters
        The learner's nominal linear model of the plant.
    wf_relative, we : float
        NOILC weights (see :class:`~wirebonder_ff.core.noilc.NoilcSolver`).
    grid_points : int
        Global-search size of the fit.
    ilc_bf_w_relative : float
        ILC-BF robustness weight.
    max_bad_fraction : float
        Trials with more rejected, lost or late samples than this are not learned from.
    divergence_factor : float
        Rms growth over the best trial that counts as divergence.
    max_rollbacks : int
        Rollbacks allowed in one run_ilc call.

    """

    def __init__(self, nominal_model, wf_relative=1e-6, we=1.0, grid_points=24,
                 ilc_bf_w_relative=1e-8, max_bad_fraction=0.01, divergence_factor=2.0,
                 max_rollbacks=3):
        self.nominal_model = nominal_model
        self.max_bad_fraction = max_bad_fraction
        self.divergence_factor = divergence_factor
        self.max_rollbacks = max_rollbacks
        self.events = []
        self.wf_relative = wf_relative
        self.we = we
        self.grid_points = grid_points
        self.ilc_bf_w_relative = ilc_bf_w_relative
        self._models = {}
        self.reset()

    def reset(self):
        """Forget every learned signal and parameter."""
        self.reference = None
        self.task_id = None
        self.feedforward = None      # f of the last NOILC trial [A]
        self.next_feedforward = None  # f after the last update [A]
        self.noilc_rms = []
        self.wiener = None
        self.linear = None
        self.ilc_bf = {}

    def state(self):
        """
        Return the learned state as ``(arrays, header)`` for :mod:`.persistence`.

        Returns
        -------
        tuple
            Arrays (signals [m] / [A]) and a JSON-serialisable header.

        """
        arrays = {'reference': self.reference, 'feedforward': self.feedforward,
                  'next_feedforward': self.next_feedforward}
        header = {'task_id': self.task_id, 'noilc_rms': list(self.noilc_rms),
                  'wiener': self.wiener.as_dict() if self.wiener else None,
                  'linear': self.linear.as_dict() if self.linear else None,
                  'ilc_bf': {m: {'theta': [float(v) for v in r.theta], 'thetas': r.thetas,
                                 'rms_error': r.rms_error,
                                 'phi': r.phi if math.isfinite(r.phi) else None}
                             for m, r in self.ilc_bf.items()}}
        return arrays, header

    def restore(self, arrays, header):
        """
        Load a state written by :meth:`state`.

        Raises
        ------
        ValueError
            If the pieces do not fit together (lengths, missing signals).

        """
        ref = arrays.get('reference')
        for name in ('feedforward', 'next_feedforward'):
            sig = arrays.get(name)
            if sig is not None and (ref is None or sig.shape != ref.shape or sig.ndim != 1):
                raise ValueError(f'state: {name} does not match the stored reference')
        self.reset()
        self.reference = ref
        self.feedforward = arrays.get('feedforward')
        self.next_feedforward = arrays.get('next_feedforward')
        self.task_id = header.get('task_id')
        self.noilc_rms = [float(v) for v in header.get('noilc_rms', [])]
        if header.get('wiener'):
            self.wiener = WienerFit.from_dict(header['wiener'])
        if header.get('linear'):
            self.linear = WienerFit.from_dict(header['linear'])
        for mode, res in (header.get('ilc_bf') or {}).items():
            phi = res.get('phi')
            self.ilc_bf[mode] = IlcBfResult(theta=np.asarray(res['theta'], dtype=float),
                                            thetas=res.get('thetas', []),
                                            rms_error=res.get('rms_error', []),
                                            phi=math.inf if phi is None else float(phi))

    def process_sensitivity(self, sample_time, gains):
        """Return the (cached) SP_hat of the nominal model with a controller."""
        key = ('sp', self.nominal_model, sample_time, gains)
        if key not in self._models:
            nominal = replace(self.nominal_model, servo_rate_hz=1.0 / sample_time)
            self._models = {k: v for k, v in self._models.items() if k[0] != 'sp'}
            self._models[key] = ProcessSensitivity.from_models(nominal, gains)
        return self._models[key]

    def model(self, sample_time, gains, end_samples=0):
        """Return the (cached) SP_hat and NOILC solver for a controller."""
        sp = self.process_sensitivity(sample_time, gains)
        key = ('noilc', id(sp), self.wf_relative, self.we, end_samples)
        if key not in self._models:
            self._models = {k: v for k, v in self._models.items() if k[0] != 'noilc'}
            self._models[key] = NoilcSolver(sp, self.wf_relative, self.we,
                                            end_samples=end_samples,
                                            ramp_samples=min(end_samples // 2, 40))
        return sp, self._models[key]

    def run_ilc(self, backend, trials, progress=None, keep=False):
        """
        NOILC trials on the backend's current task, with a divergence guard.

        A trial whose fraction of rejected, lost or late samples exceeds
        ``max_bad_fraction`` is not learned from (its f is run again). When the
        rms error grows beyond ``divergence_factor`` times the best so far, f is
        rolled back to the best one and wf_relative raised tenfold for the rest
        of the call; after ``max_rollbacks`` rollbacks the call stops with a
        LearningError, keeping the best f. What happened is in ``self.events``.

        Parameters
        ----------
        backend : object
            Trial backend (see the module docstring).
        trials : int
            Number of trials; each is followed by an update.
        progress : callable, optional
            ``progress(index, record)`` after every trial.
        keep : bool
            Continue from the learned signal if it belongs to the same task.

        Returns
        -------
        list of float
            Rms error of every trial [m].

        """
        sp, solver = self.model(backend.sample_time, backend.gains, backend.settle_samples)
        f = self.next_feedforward if keep else None
        prior = list(self.noilc_rms) if keep else []
        rms, self.events = [], []
        best = (math.inf, None)
        rollbacks = skipped = 0

        def roll_back(j, why):
            nonlocal rollbacks, solver, f
            rollbacks += 1
            self.feedforward = best[1]
            self.next_feedforward = f = best[1]
            if rollbacks > self.max_rollbacks:
                raise LearningError(
                    f'NOILC diverges ({why} after {rollbacks - 1} rollbacks); kept the best '
                    f'f (rms {best[0]:.3g} m); check the nominal model or raise '
                    'ilc.wf_relative')
            wf = solver.wf_relative * 10.0
            self.events.append(f'trial {j + 1}: {why}: rolled back to the best f, '
                               f'wf_relative raised to {wf:.3g}')
            solver = NoilcSolver(sp, wf, self.we, end_samples=solver.end_samples,
                                 ramp_samples=solver.ramp_samples)

        for j in range(int(trials)):
            spec = FeedforwardSpec('none') if f is None else \
                FeedforwardSpec('ilc', signal=tuple(f))
            rec = backend.run(spec)
            if rec.meta.get('aborted') and best[1] is not None and \
                    'error_limit' in rec.meta.get('abort_reason', 'error_limit'):
                rms.append(rec.rms_error if rec.r.size else math.inf)
                self.noilc_rms = prior + rms
                if progress is not None:
                    progress(j, rec)
                roll_back(j, 'trial aborted at the error limit')
                continue
            self._check_record(rec)
            if self.task_id is not None and self.task_id != rec.meta.get('task_id') \
                    and (keep or j > 0):
                raise LearningError('the task changed during NOILC')
            rms.append(rec.rms_error)
            self.noilc_rms = prior + rms
            bad = (rec.meta.get('rejected', 0) + rec.meta.get('lost', 0)
                   + rec.meta.get('late', 0)) / rec.r.size
            if bad > self.max_bad_fraction:
                skipped += 1
                self.events.append(f'trial {j + 1}: {100 * bad:.2g} % rejected, lost or late '
                                   'samples; not learned from')
                if progress is not None:
                    progress(j, rec)
                if skipped >= 3:
                    raise LearningError(f'{skipped} consecutive trials with more than '
                                        f'{100 * self.max_bad_fraction:g} % bad samples')
                continue
            skipped = 0
            self.reference = rec.r.copy()
            self.task_id = rec.meta.get('task_id')
            self.feedforward = rec.f.copy()
            if rec.rms_error < best[0]:
                best = (rec.rms_error, rec.f.copy())
            elif rec.rms_error > self.divergence_factor * best[0]:
                if progress is not None:
                    progress(j, rec)
                roll_back(j, f'rms {rec.rms_error:.3g} m > {self.divergence_factor:g} x best '
                             f'{best[0]:.3g} m')
                continue
            f = solver.update(rec.e, rec.f).f
            self.next_feedforward = f
            if progress is not None:  # after the update: a saved state includes it
                progress(j, rec)
        if best[1] is not None and rms and rms[-1] > 1.1 * best[0] and \
                math.isfinite(self.divergence_factor):  # the guard is on
            self.feedforward = best[1]  # what is fitted: the f of the best trial
            self.events.append(f'kept the f of the best trial (rms {best[0]:.3g} m) as '
                               'the NOILC result; the last trial had '
                               f'{rms[-1]:.3g} m')
        return rms

    def _check_record(self, rec):
        if rec.meta.get('aborted'):
            raise LearningError(f'trial {rec.meta.get("trial_id")} was aborted: '
                                f'{rec.meta.get("abort_reason", "error limit")}')
        if not np.all(np.isfinite(rec.signals)):
            raise LearningError('the trial record has non-finite values')

    def fit(self, backend_sample_time, gains):
        """
        Control-relevant fit on the last NOILC result (and the linear fit).

        Returns
        -------
        WienerFit
            The Wiener fit; the linear one is in ``self.linear``.

        """
        if self.feedforward is None:
            raise LearningError('no NOILC result to fit: call run_ilc first')
        sp = self.process_sensitivity(backend_sample_time, gains)
        self.linear = fit_linear(sp, self.feedforward, self.reference)
        self.wiener = fit_wiener(sp, self.feedforward, self.reference,
                                 grid_points=self.grid_points)
        return self.wiener

    def run_ilc_bf(self, backend, trials, mode='wiener', progress=None):
        """
        ILC-BF relearning of theta on the backend's current task.

        Parameters
        ----------
        backend : object
            Trial backend.
        trials : int
            Number of trials.
        mode : str
            ``wiener`` (phi fixed at the fitted value) or ``linear``.
        progress : callable, optional
            ``progress(index, theta, record)``.

        Returns
        -------
        IlcBfResult
            History and final theta.

        """
        fit = self.wiener if mode == 'wiener' else self.linear
        if fit is None:
            raise LearningError(f'no {mode} fit yet: call fit_wiener first')
        sp = self.process_sensitivity(backend.sample_time, backend.gains)
        phi = fit.phi if mode == 'wiener' else math.inf
        ff_mode = 'wiener' if math.isfinite(phi) else 'linear'
        reference = {}

        def runner(theta):
            spec = FeedforwardSpec(ff_mode, theta=tuple(theta),
                                   phi=phi if math.isfinite(phi) else 1.0)
            rec = backend.run(spec)
            self._check_record(rec)
            reference.setdefault('r', rec.r.copy())
            return rec

        # The reference comes with the first record: learn from it.
        first = runner(fit.theta)
        result = run_ilc_bf(_Replay(first, runner), sp, first.r, fit.theta, trials, phi=phi,
                            w_relative=self.ilc_bf_w_relative, progress=progress)
        self.ilc_bf[mode] = result
        return result


class _Replay:
    """Trial runner that returns a prerecorded first trial, then runs the rest."""

    def __init__(self, first, runner):
        self._first = first
        self._runner = runner

    def __call__(self, theta):
        if self._first is not None:
            rec, self._first = self._first, None
            return rec
        return self._runner(theta)
