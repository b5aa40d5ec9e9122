"""
The learner's fit and ILC-BF steps: the control-relevant fit, the model choice, ILC-BF.

:class:`FitSteps` is a base of
:class:`~wirebonder_ff.core.learning.FeedforwardLearner` (as
:class:`~wirebonder_ff.core.learning_machine.MachineSteps` is): on the last
NOILC result :meth:`FitSteps.fit` runs the linear and the paper's Wiener fit
(:mod:`.wiener`) and the choice between the feedforward models
(:mod:`.model_choice`); :meth:`FitSteps.chosen_feedforward` and
:meth:`FitSteps.model_fit` give their results; :meth:`FitSteps.run_ilc_bf`
relearns theta by ILC-BF (:mod:`.ilc_bf`) on a trial backend. The methods use
the learner's state and its ``process_sensitivity``, ``_learning_under`` and
``_check_record``.
"""

import math

import numpy as np

from .bases import DEFAULT_BASES
from .closed_loop_model import ClosedLoopModel
from .correction import corrected_error
from .feedforward import FeedforwardSpec, preview
from .feedforward_models import LEAST_RIPPLE_PERIOD, with_ripple_period
from .ilc_bf import run_ilc_bf
from .learning_machine import LearningError
from .model_choice import choose_model
from .model_specs import model_spec
from .trials import TrialRecord
from .wiener import fit_linear, fit_wiener

__all__ = ['FitSteps', 'SIMULATED_CONVERGENCE']

#: A simulated inverse is fitted only when NOILC's best rms is within this factor of its
#: trial-to-trial noise estimate: its output error compares the model's trial with the
#: measured one, which before convergence carries what the previous trial left (a
#: friction stage creeping at the start, the integrator), not in the model. Measured on a
#: 3-move task at 30 x the noise: fitted m/Kf 1.2e-3 off, worse than the Coulomb rows.
SIMULATED_CONVERGENCE = 3.0


class FitSteps:
    """The fit, model-choice and ILC-BF steps of the learner (a base class)."""

    def fit(self, backend_sample_time, gains, delay_samples=None):
        """
        Control-relevant fit on the last NOILC result (and the linear fit).

        ``delay_samples``: the loop delay d of the backend (its ``delay_samples``);
        None: that of the backend of the last
        :meth:`~wirebonder_ff.core.learning.FeedforwardLearner.run_ilc` (0 before any).

        Returns
        -------
        WienerFit
            The Wiener fit; the linear one is in ``self.linear``.

        """
        if self.feedforward is None:
            raise LearningError('no NOILC result to fit: call run_ilc first')
        if delay_samples is None:
            delay_samples = self.delay_samples
        sp = self.process_sensitivity(backend_sample_time, gains, delay_samples)
        self._learning_under(backend_sample_time, gains, delay_samples)
        # SP_hat holds the loop delay and the drive's (model.delay_samples): f_NOILC leads r
        # by both, so F(theta) acts on r previewed by both (the controller previews by the
        # loop delay and by feedforward.preview_samples = the drive's).
        drive = self.drive_preview
        r = preview(self.reference, delay_samples + drive)
        self.linear = fit_linear(sp, self.feedforward, r)
        self.wiener = fit_wiener(sp, self.feedforward, r, grid_points=self.grid_points)
        self.linear.preview_samples = self.wiener.preview_samples = drive
        self.models, self.models_skipped = None, ''
        try:
            finite = [v for v in self.noilc_rms if math.isfinite(v)]
            noise = min(finite) if finite else None  # NOILC's best rms, from the trials
            converged = noise is None or self.noise_rms is None or \
                noise <= SIMULATED_CONVERGENCE * self.noise_rms
            loop = self.closed_loop_model(backend_sample_time, gains, delay_samples) \
                if converged else None
            why = '' if converged else (
                f'NOILC not converged: best rms {noise:.3g} m > {SIMULATED_CONVERGENCE:g} x '
                f'its noise estimate {self.noise_rms:.3g} m')
            period = self.fit_ripple_period
            if period and not self.ripple_period:
                ripple = self.identification.force_ripple
                self.events.append(
                    f'fit: the ripple models take the period {period * 1e3:.5g} mm of the '
                    f'{ripple.amplitude * 100:.3g} % force ripple found by identification')
            candidates = with_ripple_period(self.candidates, period)
            self.models = choose_model(sp, self.feedforward, r, candidates,
                                       noise_rms=noise, closed_loop=loop,
                                       simulated_reason=why)
        except ValueError as err:  # e.g. a one-move task: nothing to cross-validate on
            if 'cross-validation' not in str(err):
                raise
            self.models_skipped = f"no model choice: {err}; the paper's fit is applied"
            self.events.append(self.models_skipped)
        else:
            for fit in self.models.fits.values():
                fit.preview_samples = drive
        return self.wiener

    @property
    def fit_ripple_period(self):
        """
        Return the ripple period the fit gives its ripple candidates [m]; 0: they estimate it.

        ``fit.ripple_period`` when set; else the period of a force ripple the
        identification found in its excitation trials
        (:mod:`~wirebonder_ff.core.force_ripple`: they travel over a period or
        more, the training task often less); else 0 (the fit estimates it from
        the training trials).
        """
        if self.ripple_period:
            return self.ripple_period
        found = getattr(self.identification, 'force_ripple', None)
        if found is None or not found.found or found.period < LEAST_RIPPLE_PERIOD:
            return 0.0
        return found.period

    def closed_loop_model(self, sample_time, gains, delay_samples):
        """
        Return the loop of the last NOILC trials as the model sees it (output-error fits).

        The task's reference, the feedback gains, the loop delay, the nominal
        drive delay and motor constant, and the measured error of the f_NOILC trial
        (:class:`~.closed_loop_model.ClosedLoopModel`).
        """
        return ClosedLoopModel(self.reference, sample_time, gains, delay_samples,
                               self.drive_preview, self.nominal_model.motor_constant,
                               measured=self.feedforward_error)

    @property
    def drive_preview(self):
        """Return the preview beyond the loop delay: the nominal drive delay [samples]."""
        return int(self.nominal_model.delay_samples)

    def chosen_feedforward(self):
        """
        Return the FeedforwardSpec of the best model of the last fit.

        When the best model is the paper's class (``[velocity, acceleration]``,
        ``atanh``), it is the paper's fit (``self.wiener``, the one reported as
        ``wiener``), so the default applies exactly what it always did.
        """
        if self.models is None and self.wiener is not None:  # no choice was possible
            return _fit_spec(self.wiener)
        best = self.model_fit()
        if best.spec.bases == DEFAULT_BASES and best.spec.nonlinearity == 'atanh' \
                and self.wiener is not None and math.isfinite(self.wiener.phi):
            return _fit_spec(self.wiener)
        return model_spec(best)

    def model_fit(self, name=None):
        """
        Return a fitted model of the last fit.

        Parameters
        ----------
        name : str, optional
            A name of ``fit.candidates``; default (None or '') the best model.

        Returns
        -------
        wirebonder_ff.core.feedforward_models.ModelFit

        """
        if self.models is None:
            raise LearningError('no feedforward models fitted yet: call fit_wiener first')
        name = name or self.models.best
        if name not in self.models.fits:
            raise LearningError(f'no fitted model {name!r}; the last fit has '
                                f'{", ".join(self.models.fits)}')
        return self.models.fits[name]

    def run_ilc_bf(self, backend, trials, mode='wiener', progress=None, model=None):
        """
        ILC-BF relearning of theta on the backend's current task.

        Parameters
        ----------
        backend : object
            Trial backend.
        trials : int
            Number of trials.
        mode : str
            ``wiener`` (phi fixed at the fitted value), ``linear``, or ``model``
            (the fitted model ``model``, its nonlinearity fixed, its bases).
        progress : callable, optional
            ``progress(index, theta, record)``.
        model : str, optional
            For ``mode='model'``: a fitted model's name; default the best.

        Returns
        -------
        IlcBfResult
            History and final theta; stored in ``self.ilc_bf`` under ``mode``
            (``model:<name>`` for a model).

        """
        if mode == 'model':
            return self._run_model_ilc_bf(backend, trials, self.model_fit(model), progress)
        fit = self.wiener if mode == 'wiener' else self.linear
        if fit is None:
            raise LearningError(f'no {mode} fit yet: call fit_wiener first')
        sp = self.process_sensitivity(backend.sample_time, backend.gains, _loop_delay(backend))
        phi = fit.phi if mode == 'wiener' else math.inf
        ff_mode = 'wiener' if math.isfinite(phi) else 'linear'
        reference = {}

        def runner(theta):
            spec = FeedforwardSpec(ff_mode, theta=tuple(theta),
                                   phi=phi if math.isfinite(phi) else 1.0,
                                   preview_samples=fit.preview_samples)
            rec = backend.run(spec)
            self._check_record(rec)
            reference.setdefault('r', rec.r.copy())
            e = corrected_error(rec, sp)  # late commands corrected for, as in NOILC
            if np.shares_memory(e, rec.signals):
                return rec
            signals = rec.signals.copy()
            signals[2] = e
            return TrialRecord(signals=signals, meta=rec.meta)

        # The reference comes with the first record: learn from it.
        first = runner(fit.theta)
        result = run_ilc_bf(_Replay(first, runner), sp,
                            preview(first.r, _loop_delay(backend) + fit.preview_samples),
                            fit.theta, trials, phi=phi,
                            w_relative=self.ilc_bf_w_relative, progress=progress)
        self.ilc_bf[mode] = result
        return result

    def _run_model_ilc_bf(self, backend, trials, fit, progress):
        """ILC-BF of theta of a fitted model, its nonlinearity fixed."""
        # As in the paper's ILC-BF: SP_hat with the loop delay, F(theta) on the reference
        # the controller previews (loop delay and the fit's drive preview).
        delay = _loop_delay(backend)
        sp = self.process_sensitivity(backend.sample_time, backend.gains, delay)

        def runner(theta):
            rec = backend.run(model_spec(fit, theta))
            self._check_record(rec)
            return rec

        first = runner(fit.theta)
        phi = fit.nonlinearity.parameters().get('phi')
        result = run_ilc_bf(_Replay(first, runner), sp,
                            preview(first.r, delay + fit.preview_samples), fit.theta, trials,
                            phi=math.inf if phi is None else phi,
                            w_relative=self.ilc_bf_w_relative, progress=progress,
                            bases=fit.spec.bases, nonlinearity=fit.nonlinearity,
                            coulomb_velocity=fit.coulomb_velocity,
                            ripple_period=fit.ripple_period, inverse=fit.spec.inverse)
        self.ilc_bf[f'model:{fit.spec.name}'] = result
        return result


def _fit_spec(fit):
    """Return the FeedforwardSpec of the paper's or the linear fit (linear: phi inf)."""
    if math.isfinite(fit.phi):
        return FeedforwardSpec('wiener', theta=tuple(fit.theta), phi=fit.phi,
                               preview_samples=fit.preview_samples)
    return FeedforwardSpec('linear', theta=tuple(fit.theta),
                           preview_samples=fit.preview_samples)


def _loop_delay(backend):
    """Return the loop delay d of a backend [samples] (0 for one without the attribute)."""
    return int(getattr(backend, 'delay_samples', 0))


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
