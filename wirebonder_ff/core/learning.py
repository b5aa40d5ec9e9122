"""
The learning procedure of the paper, independent of how trials are run.

:class:`FeedforwardLearner` holds what has been learned (the NOILC signal, the
fitted parameters, the trial history) and runs NOILC, the control-relevant fit
and ILC-BF against a *trial backend*: any object with

- ``sample_time`` [s] and ``gains`` (PidGains of the controller),
- ``settle_samples`` (the task's final rest, where NOILC keeps f at zero),
- ``delay_samples`` (the loop delay d, ``servo.delay_samples``: SP_hat includes
  z^-d; a backend without it has d = 0),
- ``run(spec)`` returning a :class:`~wirebonder_ff.core.trials.TrialRecord`
  of one trial of the backend's current task with feedforward ``spec``;
- for :meth:`FeedforwardLearner.identify`, ``run_excitation(reference,
  feedforward)`` returning the record of one trial with that r and f.

The offline core uses :class:`~wirebonder_ff.core.simulated_backend.SimulationBackend`;
the ``ilc_learner`` node uses a backend that runs trials through the controller's
services and topics. Both build the learner from the ``ilc_learner`` parameter
table with :meth:`FeedforwardLearner.from_parameters`.
"""

from dataclasses import dataclass, field, replace
import math

import numpy as np

from .bases import DEFAULT_BASES
from .config import nominal_model_from
from .correction import bad_fraction, corrected_error
from .feedforward import FeedforwardSpec
from .feedforward_models import check_ripple_period, DEFAULT_CANDIDATES
from .friction import estimate_cutoff, estimate_friction, FrictionNoilc
from .identify_run import (identification_from_state, identification_state,
                           identify_settings as _identify_settings)
from .ilc_bf import IlcBfResult
from .learning_fit import _loop_delay, FitSteps
from .learning_machine import LearningError, MachineSteps
from .model_specs import restore_models
from .noilc import NoilcSolver
from .nominal import NominalModel
from .saturation_slope import estimate_slope
from .sensitivity import ProcessSensitivity
from .state_context import learning_context
from .wiener import WienerFit

__all__ = ['LearningError', 'FeedforwardLearner']

# Constructor argument -> ilc_learner parameter (wirebonder_ff.core.parameter_table.PARAMETERS).
_PARAMETERS = {'wf_relative': 'ilc.wf_relative', 'we': 'ilc.we',
               'grid_points': 'fit.grid_points', 'ilc_bf_w_relative': 'ilc_bf.w_relative',
               'max_bad_fraction': 'ilc.max_bad_fraction',
               'divergence_factor': 'ilc.divergence_factor', 'candidates': 'fit.candidates',
               'ripple_period': 'fit.ripple_period',
               'initial': 'ilc.initial',
               'robust_filter': 'ilc.robust_filter', 'robust_margin': 'ilc.robust_margin',
               'robust_k_std': 'ilc.robust_k_std', 'friction_model': 'ilc.friction_model',
               'noise_gain': 'ilc.noise_gain', 'saturation_model': 'ilc.saturation_model'}


#: Relative uncertainty of the late-command correction (the model error of SP_hat) [-].
LATE_CORRECTION_DOUBT = 0.1

#: A trial whose correction doubt exceeds this fraction of the best rms is not learned from.
LATE_SKIP_FRACTION = 0.5
#: Least learning gain of the noise-aware update (``ilc.noise_gain``).
NOISE_GAIN_MIN = 0.1
#: The gain is lowered only once the error's mean square falls by less than this factor.
NOISE_GAIN_STALL = 0.5


def _rms(x):
    return float(np.sqrt(np.mean(x * x)))


@dataclass
class _NoilcRun:
    """The state of one :meth:`FeedforwardLearner.run_ilc` call."""

    sp: ProcessSensitivity
    solver: NoilcSolver
    f: object  # the f of the next trial [A]; None: no feedforward
    prior: list  # rms history before this call [m]
    keep: bool
    progress: object
    rms: list = field(default_factory=list)
    best_rms: float = math.inf  # of the error corrected for late commands [m]
    best_f: object = None
    best_e: object = None  # the corrected error of the trial of best_f [m]
    last_judged: object = None  # rms of the last learned trial, corrected [m], or None
    rollbacks: int = 0
    skipped: int = 0
    robustness: object = None  # RobustnessFilter applied after every update, or None
    gains: object = None  # the controller's PidGains
    friction: object = None  # FrictionEstimate of the first trial, or None
    friction_solver: object = None  # FrictionNoilc on run.solver, or None
    predicted: object = None  # SP_hat's prediction of the next trial's error [m], or None
    last_error: object = None  # the corrected error of the last update [m]
    noise_ms: float = math.inf  # least innovation mean square / 2 so far [m^2]
    gains_used: list = field(default_factory=list)  # the learning gain of every update

    def report(self, j, rec):
        if self.progress is not None:
            self.progress(j, rec)


class FeedforwardLearner(MachineSteps, FitSteps):
    """
    NOILC, the control-relevant Wiener fit and ILC-BF, with their state.

    Parameters
    ----------
    nominal_model : wirebonder_ff.core.nominal.NominalModel
        The learner's nominal linear model of the plant (PlantParameters are
        taken as their linear part, :meth:`NominalModel.from_plant_parameters`).
    wf_relative, we : float
        NOILC weights (see :class:`~wirebonder_ff.core.noilc.NoilcSolver`).
    grid_points : int
        Global-search size of the fit.
    ilc_bf_w_relative : float
        ILC-BF robustness weight.
    max_bad_fraction : float
        Trials with more rejected or lost samples than this are not learned from.
    divergence_factor : float
        Rms growth over the best trial that counts as divergence.
    max_rollbacks : int
        Rollbacks allowed in one run_ilc call.
    candidates : sequence of str or ModelSpec, optional
        The feedforward models :meth:`fit` fits and chooses from (``fit.candidates``);
        default :data:`~wirebonder_ff.core.feedforward_models.DEFAULT_CANDIDATES`.
    ripple_period : float
        The force ripple's period the ripple candidates use (``fit.ripple_period``,
        e.g. the magnet pole pitch) [m]; 0: each estimates it from the trials
        (:func:`~wirebonder_ff.core.feedforward_models.with_ripple_period`).
    initial : str
        ``nominal``: a fresh NOILC run starts from the model's rigid-body
        feedforward ``F(theta_nom) r``, ``theta_nom = (d/Kf, m/Kf)``; ``zero``:
        from feedback only.
    robust_filter : bool
        With an identified FRF (:meth:`identify`), filter f with the robustness
        filter Q after every NOILC update.
    robust_margin, robust_k_std : float
        Required margin and uncertainty width of Q (:mod:`.robustness`).
    identify_settings : dict, optional
        ``identify.*`` parameters (default: the table's defaults).
    friction_model : bool
        Learn through the Coulomb friction found in the first trial (:mod:`.friction`).
    noise_gain : bool
        Lower the learning gain once the error is near the trial-to-trial noise
        that SP_hat cannot predict (:meth:`_noise_gain`).
    saturation_model : bool
        Learn through the saturation's slope fitted to every trial
        (:mod:`.saturation_slope`) when it departs from 1.

    """

    def __init__(self, nominal_model, *, wf_relative=1e-6, we=1.0, grid_points=24,
                 ilc_bf_w_relative=1e-8, max_bad_fraction=0.01, divergence_factor=2.0,
                 max_rollbacks=3, candidates=None, ripple_period=0.0, initial='nominal',
                 robust_filter=True, robust_margin=0.1, robust_k_std=3.0,
                 identify_settings=None, friction_model=True, noise_gain=True,
                 saturation_model=True):
        self.candidates = tuple(DEFAULT_CANDIDATES if candidates is None else candidates)
        check_ripple_period(ripple_period)
        self.ripple_period = float(ripple_period)
        if not isinstance(nominal_model, NominalModel):
            nominal_model = NominalModel.from_plant_parameters(nominal_model)
        if initial not in ('nominal', 'zero'):
            raise ValueError(f'initial = {initial!r} must be nominal or zero')
        self.nominal_model = nominal_model
        self.initial = initial
        self.robust_filter = bool(robust_filter)
        self.friction_model = bool(friction_model)
        self.noise_gain = bool(noise_gain)
        self.saturation_model = bool(saturation_model)
        self.friction = None  # FrictionEstimate of the last run_ilc (diagnostics)
        self.robust_margin = float(robust_margin)
        self.robust_k_std = float(robust_k_std)
        self.identify_settings = identify_settings or _identify_settings({})
        self.robustness = None      # RobustnessFilter of the last run_ilc (diagnostics)
        self.max_bad_fraction = max_bad_fraction
        self.divergence_factor = divergence_factor
        self.max_rollbacks = max_rollbacks
        self.events = []
        self.wf_relative = wf_relative
        self.we = we
        self.grid_points = grid_points
        self.ilc_bf_w_relative = ilc_bf_w_relative
        self._models = {}
        self.delay_samples = 0  # the loop delay of the last run_ilc backend
        self.reset()

    @staticmethod
    def settings(values, servo_rate_hz=None):
        """
        Return the constructor arguments from an ``ilc_learner`` parameter dict.

        Parameters
        ----------
        values : dict
            ``{name: value}`` of the ``ilc_learner`` table (``model.*``, ``ilc.*``,
            ``fit.grid_points``, ``ilc_bf.w_relative``; other entries are ignored).
        servo_rate_hz : float, optional
            Sample rate of the nominal model [Hz]
            (:func:`~wirebonder_ff.core.config.nominal_model_from`).

        Returns
        -------
        dict
            ``nominal_model``, ``wf_relative``, ``we``, ``grid_points``,
            ``ilc_bf_w_relative``, ``max_bad_fraction``, ``divergence_factor``.

        """
        out = {'nominal_model': nominal_model_from(values, servo_rate_hz),
               'identify_settings': _identify_settings(values)}
        out.update({arg: values[name] for arg, name in _PARAMETERS.items() if name in values})
        return out

    @classmethod
    def from_parameters(cls, values, servo_rate_hz=None, **overrides):
        """
        Build a learner from an ``ilc_learner`` parameter dict (see :meth:`settings`).

        ``overrides`` replace single constructor arguments (e.g.
        ``divergence_factor=math.inf`` turns the divergence guard off).
        """
        return cls(**{**cls.settings(values, servo_rate_hz), **overrides})

    def apply_parameters(self, values, servo_rate_hz=None):
        """
        Take new ``ilc_learner`` parameters, keeping what has been learned.

        The cached models (SP_hat, the NOILC solver) are rebuilt when next used.
        """
        for arg, value in self.settings(values, servo_rate_hz).items():
            setattr(self, arg, value)
        self._models = {}

    def reset(self):
        """Forget every learned signal and parameter."""
        self.reference = None
        self.task_id = None
        self.feedforward = None      # f of the last NOILC trial [A]
        self.feedforward_error = None  # its error, corrected for late commands [m]
        self.next_feedforward = None  # f after the last update [A]
        self.noilc_rms = []
        self.wiener = None
        self.linear = None
        self.models = None  # ModelChoice of the last fit
        self.models_skipped = ''  # why the last fit chose no model
        self.ilc_bf = {}
        self.identification = None  # IdentificationResult of the last identify()
        self.measured_frf = None    # FrfEstimate of a refused identification
        self.learned_under = None  # servo rate, model, feedback of the learning (a dict)
        self.learning_gains = []  # the learning gain of every update of the last run_ilc
        self.noise_rms = None  # its estimate of the trial-to-trial noise rms [m], or None
        self.slope = None  # SlopeEstimate of the last learned trial, or None

    def _learning_under(self, backend_sample_time, gains, loop_delay=None):
        delay = self.delay_samples if loop_delay is None else loop_delay
        self.learned_under = learning_context(self.nominal_model, backend_sample_time, gains,
                                              loop_delay=delay)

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
        if self.feedforward_error is not None:
            arrays['feedforward_error'] = self.feedforward_error
        ident = None
        if self.identification is not None:
            arrays['identification_frf'], ident = identification_state(self.identification)
        header = {'task_id': self.task_id, 'noilc_rms': list(self.noilc_rms),
                  'wiener': self.wiener.as_dict() if self.wiener else None,
                  'linear': self.linear.as_dict() if self.linear else None,
                  'ilc_bf': {m: {'theta': [float(v) for v in r.theta], 'thetas': r.thetas,
                                 'rms_error': r.rms_error,
                                 'phi': r.phi if math.isfinite(r.phi) else None,
                                 'bases': list(r.bases), 'nonlinearity': r.nonlinearity}
                             for m, r in self.ilc_bf.items()},
                  'models': self.models.as_results() if self.models else None,
                  'identification': ident,
                  'delay_samples': int(self.delay_samples)}
        if self.learned_under is not None:
            header['learned_under'] = dict(self.learned_under, **(
                {'task': self.task_id} if self.task_id is not None else {}))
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
        for name in ('feedforward', 'next_feedforward', 'feedforward_error'):
            sig = arrays.get(name)
            if sig is not None and (ref is None or sig.shape != ref.shape or sig.ndim != 1):
                raise ValueError(f'state: {name} does not match the stored reference')
        self.reset()
        self.reference = ref
        self.feedforward = arrays.get('feedforward')
        self.next_feedforward = arrays.get('next_feedforward')
        # An older file has no error of the f_NOILC trial: the output-error fits then
        # take the trial as tracking perfectly (the error of a converged NOILC).
        self.feedforward_error = arrays.get('feedforward_error')
        self.task_id = header.get('task_id')
        self.learned_under = header.get('learned_under')
        if self.learned_under is not None and not isinstance(self.learned_under, dict):
            raise ValueError('state: learned_under is not a mapping')
        self.noilc_rms = [float(v) for v in header.get('noilc_rms', [])]
        delay = header.get('delay_samples', 0)  # a file without it: learned at d = 0
        if isinstance(delay, bool) or not isinstance(delay, int) or delay < 0:
            raise ValueError(f'state: delay_samples = {delay!r} is not an integer >= 0')
        self.delay_samples = delay  # what fit() uses by default, as after run_ilc
        if header.get('wiener'):
            self.wiener = WienerFit.from_dict(header['wiener'])
        if header.get('linear'):
            self.linear = WienerFit.from_dict(header['linear'])
        for mode, res in (header.get('ilc_bf') or {}).items():
            phi = res.get('phi')
            self.ilc_bf[mode] = IlcBfResult(theta=np.asarray(res['theta'], dtype=float),
                                            thetas=res.get('thetas', []),
                                            rms_error=res.get('rms_error', []),
                                            phi=math.inf if phi is None else float(phi),
                                            bases=tuple(res.get('bases', DEFAULT_BASES)),
                                            nonlinearity=dict(res.get('nonlinearity', {})))
        self.models = restore_models(header.get('models'))
        if header.get('identification') and arrays.get('identification_frf') is not None:
            self.identification = identification_from_state(arrays['identification_frf'],
                                                            header['identification'])

    def process_sensitivity(self, sample_time, gains, delay_samples=0):
        """
        Return the (cached) SP_hat of the nominal model with a controller.

        ``delay_samples`` is the loop delay d of the servo loop
        (``servo.delay_samples``, a known parameter of the controller, read by
        the backend): SP_hat includes z^-d.
        """
        key = ('sp', self.nominal_model, sample_time, gains, int(delay_samples))
        if key not in self._models:
            nominal = replace(self.nominal_model, servo_rate_hz=1.0 / sample_time)
            self._models = {k: v for k, v in self._models.items() if k[0] != 'sp'}
            self._models[key] = ProcessSensitivity.from_nominal(nominal, gains, delay_samples)
        return self._models[key]

    def model(self, sample_time, gains, end_samples=0, delay_samples=0):
        """
        Return the (cached) SP_hat and NOILC solver for a controller.

        The solver's weight is ``wf_relative`` relative to the peak of
        ``|SP_hat|`` without the model's drive delay (:meth:`_drive_delay_factor`).
        """
        sp = self.process_sensitivity(sample_time, gains, delay_samples)
        key = ('noilc', id(sp), self.wf_relative, self.we, end_samples)
        if key not in self._models:
            self._models = {k: v for k, v in self._models.items() if k[0] != 'noilc'}
            wf = self.wf_relative * self._drive_delay_factor(sp, sample_time, gains,
                                                             delay_samples)
            self._models[key] = NoilcSolver(sp, wf, self.we, end_samples=end_samples,
                                            ramp_samples=min(end_samples // 2, 40))
        return sp, self._models[key]

    def _drive_delay_factor(self, sp, sample_time, gains, delay_samples):
        """
        Return ``(peak |SP_hat| without the drive delay / peak |SP_hat|)^2`` (1 without one).

        The NOILC weight ``wf = wf_relative max|SP_hat|^2`` biases the learned f
        (eq. 8 penalises ``||f||``). A drive delay (``model.delay_samples``) raises
        the closed loop's resonance and with it the peak of ``|SP_hat|`` (3 x for
        two samples at the default loop: 3.9e-4 -> 1.16e-3 m/A), so a weight tied to
        that peak grows ninefold and so does the bias (the delay_2 plant settled at
        1.0 x the noise floor without noise). Scaling by the loop without the drive
        delay keeps the weight what it is for the same stage and controller without
        it (delay_2: 1.61 -> 1.23 x the floor in 10 trials; the robustness filter's
        margin is designed for the weight used).
        """
        m = self.nominal_model
        if not m.delay_samples:
            return 1.0
        nominal = replace(m, servo_rate_hz=1.0 / sample_time, delay_samples=0)
        free = ProcessSensitivity.from_nominal(nominal, gains, delay_samples)
        return min(1.0, (free.gain_scale / sp.gain_scale) ** 2)

    def run_ilc(self, backend, trials, progress=None, keep=False):
        """
        NOILC trials on the backend's current task, with a divergence guard.

        A trial whose fraction of rejected or lost samples exceeds
        ``max_bad_fraction`` is not learned from (its f is run again); late
        commands are corrected for (:func:`~.correction.corrected_error`), lost
        samples bridged. When the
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

        A fresh run (not ``keep``) starts from the nominal model's rigid-body
        feedforward (``initial`` = ``nominal``) or from feedback only. With an
        identified FRF and ``robust_filter``, every update is followed by the
        robustness filter Q (:meth:`robustness_report` has its margin; the end
        window stays zero).

        Returns
        -------
        list of float
            Rms error of every trial [m].

        """
        self.delay_samples = _loop_delay(backend)
        sp, solver = self.model(backend.sample_time, backend.gains, backend.settle_samples,
                                self.delay_samples)
        self._learning_under(backend.sample_time, backend.gains)
        run = _NoilcRun(sp=sp, solver=solver, f=self.next_feedforward if keep else None,
                        prior=list(self.noilc_rms) if keep else [], keep=keep,
                        progress=progress, gains=backend.gains)
        self.events = []
        self.learning_gains, self.noise_rms, self.slope = run.gains_used, None, None
        self.friction = None
        self._design_robustness(run, backend.gains)
        for j in range(int(trials)):
            self._noilc_trial(backend, run, j)
            if math.isfinite(run.noise_ms):
                self.noise_rms = math.sqrt(run.noise_ms)
        self._keep_best(run)
        return run.rms

    def _noilc_trial(self, backend, run, j):
        """Run NOILC trial ``j`` and learn from it (or roll back, or skip it)."""
        spec = self.initial_spec() if run.f is None else \
            FeedforwardSpec('ilc', signal=tuple(run.f))
        rec = backend.run(spec)
        if rec.meta.get('aborted') and run.best_f is not None and \
                'error_limit' in rec.meta.get('abort_reason', 'error_limit'):
            self._record_rms(run, rec.rms_error if rec.r.size else math.inf)
            run.report(j, rec)
            self._roll_back(run, j, 'trial aborted at the error limit')
            return
        self._check_record(rec)
        if self.task_id is not None and self.task_id != rec.meta.get('task_id') \
                and (run.keep or j > 0):
            raise LearningError('the task changed during NOILC')
        self._record_rms(run, rec.rms_error)
        if self._skip_bad_trial(run, j, rec):
            return
        self.reference = rec.r.copy()
        self.task_id = rec.meta.get('task_id')
        self.feedforward = rec.f.copy()
        # Late commands: learn from the error the trial would have had with them on time,
        # and judge f by it too (on the wall clock the late commands vary trial to trial).
        # Through the friction / the saturation's slope along the trial when NOILC learns
        # through them: the LTI SP_hat is 10-40 x off at rest on a friction stage.
        ltv, slope = self._ltv_model(run, rec)
        error = corrected_error(rec, run.sp if ltv is None else
                                ltv.along(rec.y, run.sp.sample_time, slope))
        self.feedforward_error = error.copy()
        late = bool(np.any(rec.u_applied != rec.u))
        judged = _rms(error) if late else rec.rms_error
        run.last_judged = judged
        # The correction is as good as SP_hat: a growth within its uncertainty (a tenth of
        # what the late commands did, test/test_core_correction.py) is not divergence.
        # SP_hat delta is what corrected_error added (bridged lost samples aside).
        effect = _rms(error - rec.e) if late else 0.0
        doubt = LATE_CORRECTION_DOUBT * effect
        if doubt > LATE_SKIP_FRACTION * run.best_rms:
            # What the late commands did is more than the error left to learn: the
            # update would teach the correction's residual. Run the same f again.
            self.events.append(f'trial {j + 1}: not learned from: its late commands '
                               f'({rec.meta.get("late", 0)}) did {effect:.3g} m rms, the '
                               f'best trial has {run.best_rms:.3g} m')
            run.report(j, rec)
            return
        if judged < run.best_rms:
            run.best_rms, run.best_f, run.best_e = judged, rec.f.copy(), error.copy()
        elif judged - doubt > self.divergence_factor * run.best_rms:
            run.report(j, rec)
            what = 'rms corrected for late commands' if late else 'rms'
            self._roll_back(run, j, f'{what} {judged:.3g} m > {self.divergence_factor:g} x '
                                    f'best {run.best_rms:.3g} m')
            return
        if run.predicted is not None:
            # What SP_hat did not predict: the trial-to-trial noise S (v_(j+1) - v_j)
            # plus the model error of the step. The part along the predicted change (a
            # gain error: the saturation, the friction's linearisation) is regressed out;
            # near convergence that takes trial j's noise too, so half the rest is
            # between sigma^2 / 2 and sigma^2: low, which errs to learning more noise,
            # never to slowing. The least estimate of the call is kept.
            innovation = error - run.predicted
            change = run.last_error - run.predicted
            cc = float(change @ change)
            if cc > 0.0:
                innovation = innovation - (float(innovation @ change) / cc) * change
            run.noise_ms = min(run.noise_ms, 0.5 * float(np.mean(innovation ** 2)))
        step = run.solver.update(error, rec.f) if ltv is None else \
            ltv.update(error, rec.f, rec.y, run.sp.sample_time, input_gain=slope)
        filtered = self._filtered(run, step.f)
        gain = self._noise_gain(run, error)
        run.last_error = error
        run.f = rec.f + gain * (filtered - rec.f)
        if filtered is step.f:
            run.predicted = error - gain * (error - step.predicted_error)
        else:
            run.predicted = error - run.sp.apply(run.f - rec.f)
        self.next_feedforward = run.f
        run.report(j, rec)  # after the update: a saved state includes it

    def _noise_gain(self, run, error):
        """
        Return the learning gain of this update, in [NOISE_GAIN_MIN, 1].

        ``1 - sigma^2 / ms(e_j)``: the share of the error's mean square that is
        not trial-to-trial noise (``sigma^2`` the noise estimate of the call), once
        the error has stopped falling fast (its mean square fell by less than
        ``NOISE_GAIN_STALL`` over the last update; before that the estimate is
        mostly the model error of the large steps). 1 with ``noise_gain`` off.
        At a gain g NOILC learns a share g of the noise of every trial: the noise
        part of the error settles at ``2 / (2 - g)`` times its mean square
        instead of up to 2 times (f = f_j + g (f_NOILC - f_j)).
        """
        ms = float(np.mean(error * error))
        gain = 1.0
        previous = math.inf if run.last_error is None else float(np.mean(run.last_error ** 2))
        if self.noise_gain and math.isfinite(run.noise_ms) and ms > NOISE_GAIN_STALL * previous:
            gain = min(1.0, max(NOISE_GAIN_MIN, 1.0 - run.noise_ms / ms))
        run.gains_used.append(gain)
        return gain

    def _friction_solver(self, run, rec):
        """
        Return the NOILC update through the friction along the trial, or None (LTI).

        The friction is estimated once per call, from its first learned trial
        (:func:`~.friction.estimate_friction`); it is used when significant.
        """
        if not self.friction_model:
            return None
        if run.friction is None:
            delay = self.delay_samples + self.nominal_model.delay_samples
            cutoff = estimate_cutoff(run.sp.sample_time, self.nominal_model.flex_frequency_hz)
            run.friction = estimate_friction(rec.y, rec.u_applied, run.sp.sample_time, delay,
                                             cutoff, lost_at=rec.meta.get('lost_at') or ())
            self.friction = run.friction
            if run.friction.significant:
                self.events.append(
                    f'Coulomb friction found: F_c/Kf {run.friction.coulomb_over_kf:.4g} A, '
                    f'v_s {run.friction.smoothing_velocity:.3g} m/s; NOILC learns through '
                    'it (time-varying model)')
        if not run.friction.significant:
            return None
        return self._ltv_solver(run, run.friction)

    def _ltv_model(self, run, rec):
        """
        Return the time-varying NOILC update for a trial and its slope, or ``(None, None)``.

        Through the Coulomb friction (:meth:`_friction_solver`) and/or the
        saturation's slope (:meth:`_input_gain`) where they are significant.
        """
        friction = self._friction_solver(run, rec)
        slope = self._input_gain(run, rec)
        if slope is not None and friction is None:
            friction = self._ltv_solver(run, None)
        return friction, slope

    def _ltv_solver(self, run, friction):
        """Return the (cached) time-varying NOILC update of the call, for ``friction``."""
        cached = run.friction_solver
        if cached is None or cached.solver is not run.solver or cached.estimate is not friction:
            nominal = replace(self.nominal_model, servo_rate_hz=1.0 / run.sp.sample_time)
            run.friction_solver = FrictionNoilc(nominal, run.gains, self.delay_samples,
                                                friction, run.solver)
        return run.friction_solver

    def _input_gain(self, run, rec):
        """
        Return the saturation's slope along the trial (:mod:`.saturation_slope`), or None.

        Estimated from every learned trial; None with ``saturation_model`` off, when
        the fit fails, or when the least slope of the trial is not significant.
        """
        if not self.saturation_model:
            return None
        model = self.nominal_model
        friction = run.friction if run.friction is not None and run.friction.significant \
            else None
        estimate = estimate_slope(
            rec.y, rec.u_applied, run.sp.sample_time, self.delay_samples + model.delay_samples,
            estimate_cutoff(run.sp.sample_time, model.flex_frequency_hz), model.mass_over_kf,
            model.damping_over_kf,
            friction.smoothing_velocity if friction is not None else 1e-3,
            lost_at=rec.meta.get('lost_at') or ())
        self.slope = estimate  # the run_ilc reply's saturation_slope (no event: routine)
        if estimate is None or not estimate.significant:
            return None
        return estimate.slope(rec.u_applied)

    def learning_models(self):
        """
        Return what the last run_ilc learned through, as plain values.

        Returns
        -------
        dict
            ``saturation_slope`` (:meth:`SlopeEstimate.as_dict` of the last learned
            trial) and ``friction`` (:meth:`FrictionEstimate.as_dict`), each None when
            off or not estimated.

        """
        return {'saturation_slope': None if self.slope is None else self.slope.as_dict(),
                'friction': None if self.friction is None else self.friction.as_dict()}

    def _record_rms(self, run, rms):
        run.rms.append(rms)
        self.noilc_rms = run.prior + run.rms

    def _skip_bad_trial(self, run, j, rec):
        """Tell whether trial ``j`` has too many bad samples to learn from (3 in a row stop)."""
        bad = bad_fraction(rec)  # late commands are corrected for, not refused
        if bad <= self.max_bad_fraction:
            run.skipped = 0
            return False
        run.skipped += 1
        self.events.append(f'trial {j + 1}: {100 * bad:.2g} % rejected or lost '
                           'samples; not learned from')
        run.report(j, rec)
        if run.skipped >= 3:
            raise LearningError(f'{run.skipped} consecutive trials with more than '
                                f'{100 * self.max_bad_fraction:g} % bad samples')
        return True

    def _roll_back(self, run, j, why):
        """Go back to the best f and raise wf_relative tenfold; stop after max_rollbacks."""
        run.rollbacks += 1
        self.feedforward, self.feedforward_error = run.best_f, run.best_e
        self.next_feedforward = run.f = run.best_f
        run.predicted = None  # SP_hat predicted the rolled-back f's error
        if run.rollbacks > self.max_rollbacks:
            raise LearningError(
                f'NOILC diverges ({why} after {run.rollbacks - 1} rollbacks); kept the best '
                f'f (rms {run.best_rms:.3g} m); check the nominal model or raise '
                'ilc.wf_relative')
        wf = run.solver.wf_relative * 10.0
        self.events.append(f'trial {j + 1}: {why}: rolled back to the best f, '
                           f'wf_relative raised to {wf:.3g}')
        run.solver = NoilcSolver(run.sp, wf, self.we, end_samples=run.solver.end_samples,
                                 ramp_samples=run.solver.ramp_samples)
        self._design_robustness(run, run.gains)

    def _keep_best(self, run):
        """With the guard on, keep the best trial's f as the result if the last was worse."""
        last = run.last_judged
        if run.best_f is not None and last is not None and last > 1.1 * run.best_rms and \
                math.isfinite(self.divergence_factor):
            self.feedforward = run.best_f  # what is fitted: the f of the best trial
            self.feedforward_error = run.best_e
            self.events.append(f'kept the f of the best trial (rms {run.best_rms:.3g} m) as '
                               'the NOILC result; the last trial had '
                               f'{last:.3g} m')

    def _check_record(self, rec):
        if rec.meta.get('aborted'):
            raise LearningError(f'trial {rec.meta.get("trial_id")} was aborted: '
                                f'{rec.meta.get("abort_reason", "error limit")}')
        if not np.all(np.isfinite(rec.signals)):
            raise LearningError('the trial record has non-finite values')
