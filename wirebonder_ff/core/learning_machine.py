"""
The learner's steps for a machine that is not its own model (issue 10).

:class:`MachineSteps` is a base of
:class:`~wirebonder_ff.core.learning.FeedforwardLearner`: the first NOILC trial
from the nominal model's feedforward (:meth:`MachineSteps.initial_spec`), the
identification of the nominal model from excitation trials
(:meth:`MachineSteps.identify`, :mod:`.identify_run`) and the robustness filter
Q of NOILC designed from the identified FRF (:mod:`.robustness`), applied after
every NOILC update.
"""

from dataclasses import replace
import math

import numpy as np

from .feedforward import FeedforwardSpec
from .frf import IdentificationError
from .identify_run import robustness_filter_for, run_identification

__all__ = ['LearningError', 'MachineSteps', 'identification_reply']


class LearningError(RuntimeError):
    """A learning step cannot run in the current state (the message says why)."""


def identification_reply(result):
    """
    Return an identification as a plain dict: results.json keys plus the Bode data.

    Parameters
    ----------
    result : wirebonder_ff.core.identification.IdentificationResult
        The fit.

    Returns
    -------
    dict
        ``result.as_dict()``, ``delay_samples`` and ``bode``: ``frequencies`` [Hz], ``frf``,
        ``frf_std``, ``model_frf`` [m/A] (arrays).

    """
    return {**result.as_dict(), 'delay_samples': int(result.delay_samples),
            'bode': {'frequencies': result.frequencies, 'frf': result.frf,
                     'frf_std': result.frf_std, 'model_frf': result.model_frf}}


class MachineSteps:
    """
    Initial feedforward, identification and robustness filter of the learner.

    Uses the learner's ``nominal_model``, ``initial``, ``robust_filter``,
    ``robust_margin``, ``robust_k_std``, ``identify_settings``,
    ``identification``, ``robustness``, ``events`` and ``_models``.
    """

    def initial_spec(self):
        """
        Return the feedforward of a fresh NOILC run's first trial.

        ``ilc.initial = nominal``: ``F(theta_nom) r`` with ``theta_nom = (d/Kf,
        m/Kf)`` of the nominal model (the controller computes it from the task's
        r: the ``linear`` mode, zero at rest), previewed by the model's drive
        delay ``model.delay_samples`` like a fitted feedforward; ``zero``: none.
        """
        if self.initial == 'zero':
            return FeedforwardSpec('none')
        m = self.nominal_model
        return FeedforwardSpec('linear', theta=(m.damping_over_kf, m.mass_over_kf),
                               preview_samples=int(m.delay_samples))

    def _design_robustness(self, run, gains):
        """
        Design Q for the solver's wf from the measured FRF (or none).

        Q is applied only when it meets ``robust_margin``: where the condition
        fails at low frequencies (a low-pass cannot help there; typically the
        lowest lines of a noisy FRF) plain NOILC with the divergence guard runs.
        """
        run.robustness = rf = None
        frf = self.measured_frf if self.measured_frf is not None else self.identification
        if frf is not None and self.robust_filter:
            # The measured FRF is from the command to y: it holds the loop delay too.
            model = replace(self.nominal_model, servo_rate_hz=1.0 / run.sp.sample_time,
                            delay_samples=self.nominal_model.delay_samples +
                            int(getattr(self, 'delay_samples', 0)))
            rf = robustness_filter_for(frf, model, gains, run.solver.wf_relative,
                                       self.robust_margin, self.robust_k_std)
            applied = rf.margin >= self.robust_margin
            run.robustness = rf if applied else None
            worst = rf.frequencies[int(np.argmax(rf.q_gain * rf.rho_worst))]
            self.events.append(
                f'robustness filter: cutoff {rf.cutoff_hz or math.inf:.4g} Hz, margin '
                f'{rf.margin:.3g} (without it {rf.margin_without_filter:.3g}, worst at '
                f'{worst:.4g} Hz); wf_relative {rf.required_wf_relative:.3g} would do '
                'without it' + ('' if applied else '; not applied: no cutoff meets the '
                                'margin'))
        self.robustness = rf
        self._robustness_applied = run.robustness is not None

    def robustness_report(self):
        """
        Return the robustness filter of the last run_ilc as a dict, or None.

        ``cutoff_hz`` (None: no filter needed), ``margin`` (``1 - max |Q| rho_wc``,
        > 0: robust monotonic convergence within the FRF's uncertainty),
        ``margin_without_filter``, ``wf_relative``, ``required_wf_relative``,
        ``applied`` (False when no cutoff meets the margin: plain NOILC ran).
        """
        if self.robustness is None:
            return None
        return {**self.robustness.as_dict(),
                'applied': bool(getattr(self, '_robustness_applied', False))}

    def _filtered(self, run, f):
        """Apply Q to an updated f; the end window keeps NOILC's own values (zero)."""
        if run.robustness is None or run.robustness.sos is None:
            return f
        out = run.robustness.apply(f)
        if run.solver.end_samples:
            out[-run.solver.end_samples:] = f[-run.solver.end_samples:]
        return out

    def identify(self, backend, progress=None):
        """
        Identify the nominal model from excitation trials and take it.

        Runs the out-and-back multisine excitation of the ``identify.*``
        settings with ``backend.run_excitation`` (:mod:`.identify_run`),
        estimates the plant FRF, fits m/Kf, d/Kf and the flexible modes
        (keeping ``motor_constant``), makes the fit the nominal model (SP_hat is
        rebuilt) and keeps the FRF for the robustness filter and the state.
        When the fit is refused, the model is kept and the measured FRF
        (``measured_frf``) still serves the robustness filter of NOILC.

        Parameters
        ----------
        backend : object
            Trial backend with ``run_excitation`` (see the module docstring).
        progress : callable, optional
            ``progress(index, record)`` after every excitation trial.

        Returns
        -------
        wirebonder_ff.core.identification.IdentificationResult
            The fit; ``as_dict()`` is results.json ``identification``,
            ``as_parameters()`` the ``model.*`` parameter values.

        Raises
        ------
        LearningError
            When the backend cannot run excitation trials.
        wirebonder_ff.core.frf.IdentificationError
            When the data do not support a fit (the message says why).

        """
        if not hasattr(backend, 'run_excitation'):
            raise LearningError('the trial backend cannot run excitation trials')
        try:
            result = run_identification(backend, self.identify_settings, self.nominal_model,
                                        progress=progress)
        except IdentificationError as err:
            # The FRF was measured but the model form does not fit it: keep the
            # nominal model, let the robustness filter use the measurement.
            self.measured_frf = getattr(err, 'frf', None)
            self._models = {}
            raise
        # The FRF is from the command to y, so the fitted input delay holds the loop
        # delay d (servo.delay_samples, in SP_hat already): the model keeps the rest,
        # the drive's own delay.
        loop = int(getattr(backend, 'delay_samples', 0))
        if result.delay_samples < loop:
            raise IdentificationError(
                f'identified input delay {result.delay_samples} samples is shorter than the '
                f'loop delay servo.delay_samples = {loop}: the excitation data do not fit '
                'this loop')
        result.delay_samples -= loop
        self.delay_samples = loop
        self.identification = result
        self.measured_frf = getattr(result, 'full_frf', None)
        self.nominal_model = replace(result.nominal_model(),
                                     servo_rate_hz=self.nominal_model.servo_rate_hz)
        self._models = {}
        return result
