"""
The learner's identification step and the robustness filter built on its FRF.

:func:`run_identification` plans the excitation from the ``identify.*``
parameters of the ``ilc_learner`` table, runs it on a trial backend with
``backend.run_excitation(reference, feedforward)`` (what the learner sees of a
trial: its record), estimates the plant FRF and fits the nominal model
(:mod:`.identification`). :func:`robustness_filter_for` designs the NOILC
robustness filter Q from that FRF (:mod:`.robustness`).
:func:`identification_state` / :func:`identification_from_state` put the FRF and
the fit into the learner's persisted state and back.

The excitation
--------------
Two trials with the same periodic multisine feedforward: one on a
constant-velocity move *out* (``+identify.velocity``), one *back*
(``-identify.velocity``), so the stage ends where it started and the travel is
``velocity x (periods + 1) x period_samples x Ts`` each way. The periods of both
are averaged (Coulomb friction is a constant force of opposite sign in the two,
absorbed by the loop's integrator; it reaches the FRF only at DC). Defaults
(chosen for an x axis of a few cm): 1000 samples per period at 2 kHz (0.5 s, odd
lines every 2 Hz, a left-out line every 8 Hz or so), 3 analysed periods plus one
transient period per trial (6 periods in all: the variance has 5 degrees of
freedom per line), a peak of 0.1 min(i_max, u_max) (gain bias of the tanh about
0.35 %), amplitudes rising with frequency up to ``knee_hz = 400`` Hz (the lowest
lines drive the velocity of the response and carry little information on m/Kf,
which the plant's 1/w^2 gain makes easy to see anyway), 15 mm/s: the predicted
peak velocity of the excitation's own response on the nominal model is about
11.5 mm/s, so the move never reverses and the smoothed friction sign stays at
+-1. Travel: 15 mm/s x 2.2 s less the ramps = 30 mm out and back (the previous single-trial
design needed 0.16 m).

Late commands (wall clock)
--------------------------
A record whose ``u_applied`` differs from ``u`` (commands that came too late, the
plant held the previous one) is not periodic any more: the late samples are a
random input perturbation whose response leaks across the periods. Its on-time
equivalent (:func:`~.correction.on_time_record`: ``e + SP_hat delta``, ``u + C
SP_hat delta``) is estimated instead, first with the current nominal model, then
again with the model that pass identified (the residual is the model error
times the perturbation's response).

An excitation trial that aborted with late commands in it (the loop stalled, not
the excitation) runs again, up to :data:`EXCITATION_RETRIES` times.
"""

from dataclasses import replace
import math
import time

import numpy as np

from .correction import on_time_record
from .excitation import design_excitation, predict_excitation_velocity
from .force_ripple import estimate_force_ripple, RippleEstimate
from .frf import estimate_frf, IdentificationError
from .identification import fit_nominal_model, IdentificationResult
from .parameter_table import node_defaults
from .robustness import design_robustness_filter
from .sensitivity import ProcessSensitivity

__all__ = ['IDENTIFY_PARAMETERS', 'identify_settings', 'plan_excitations',
           'run_identification', 'robustness_filter_for', 'identification_state',
           'identification_from_state']

#: The ``ilc_learner`` parameters of the identification step.
IDENTIFY_PARAMETERS = ('identify.band_hz', 'identify.period_samples', 'identify.periods',
                       'identify.peak_fraction', 'identify.knee_hz', 'identify.velocity',
                       'identify.i_max', 'identify.max_modes', 'identify.max_fit_error')

#: Largest input delay of the drive itself that identification tries [samples].
MAX_DRIVE_DELAY = 3

#: Largest predicted excitation velocity relative to the move's velocity.
MAX_VELOCITY_RATIO = 0.9


def identify_settings(values):
    """
    Return the identification settings from an ``ilc_learner`` parameter dict.

    Missing ``identify.*`` entries take the table's defaults.

    Raises
    ------
    ValueError
        If ``identify.band_hz`` does not hold exactly two increasing values.

    """
    defaults = node_defaults('ilc_learner')
    out = {name: values.get(name, defaults[name]) for name in IDENTIFY_PARAMETERS}
    band = [float(v) for v in out['identify.band_hz']]
    if len(band) != 2 or not band[0] < band[1]:
        raise ValueError(f'identify.band_hz = {band} must be [low, high] with low < high')
    out['identify.band_hz'] = tuple(band)
    return out


def plan_excitations(settings, sample_time, start=0.0, u_max=None):
    """
    Plan the two excitation trials (out and back).

    Parameters
    ----------
    settings : dict
        From :func:`identify_settings`.
    sample_time : float
        Ts [s].
    start : float
        Position of the stage at the first sample [m].
    u_max : float, optional
        Actuator limit [A]; default ``identify.i_max``.

    Returns
    -------
    list of wirebonder_ff.core.excitation.Excitation
        The move out (``+velocity``) and back, same multisine.

    """
    s = settings
    common = {'band_hz': s['identify.band_hz'], 'period_samples': s['identify.period_samples'],
              'periods': s['identify.periods'], 'peak_fraction': s['identify.peak_fraction'],
              'knee_hz': s['identify.knee_hz'],
              'ramp_samples': min(400, int(s['identify.period_samples']))}
    i_max = s['identify.i_max']
    u_max = i_max if u_max is None else u_max
    out = design_excitation(sample_time, i_max, u_max, velocity=s['identify.velocity'],
                            start=start, **common)
    back = design_excitation(sample_time, i_max, u_max, velocity=-s['identify.velocity'],
                             start=float(out.r[-1]), **common)
    return [out, back]


def run_identification(backend, settings, model, gains=None, progress=None):
    """
    Run the excitation trials on a backend, estimate the FRF, fit the model.

    Parameters
    ----------
    backend : object
        Trial backend with ``sample_time``, ``gains`` and
        ``run_excitation(reference, feedforward)`` returning a TrialRecord;
        ``reference`` (the task's r, optional) gives the start position,
        ``u_max`` (optional) the actuator limit.
    settings : dict
        From :func:`identify_settings`.
    model : wirebonder_ff.core.nominal.NominalModel
        The current nominal model: its ``motor_constant`` is kept, and it
        predicts the excitation's velocity (the plan is refused when the move
        could reverse).
    gains : wirebonder_ff.core.feedback.PidGains, optional
        Default ``backend.gains``.
    progress : callable, optional
        ``progress(index, record)`` after every excitation trial.

    Returns
    -------
    wirebonder_ff.core.identification.IdentificationResult
        The fit; ``seconds`` is the wall time of the estimate and fit.

    ``result.full_frf`` is the whole measured FRF (the robustness filter uses it).

    When the predicted peak velocity of the excitation's response exceeds 0.9 x
    ``identify.velocity`` (a lighter or stronger axis than the default), the
    multisine's amplitude is lowered in proportion (the travel stays).

    Raises
    ------
    IdentificationError
        When the plan would need less than a tenth of its amplitude, or the data
        do not support a fit; a refused fit carries the measured FRF as
        ``err.frf`` (an FrfEstimate; the robustness filter can still use it).

    """
    ts = backend.sample_time
    gains = backend.gains if gains is None else gains
    reference = getattr(backend, 'reference', None)
    start = float(reference[0]) if reference is not None and len(reference) else 0.0
    plans = plan_excitations(settings, ts, start, getattr(backend, 'u_max', None))
    sp = ProcessSensitivity.from_nominal(replace(model, servo_rate_hz=1.0 / ts), gains)
    v_peak = predict_excitation_velocity(plans[0], sp)
    v = abs(settings['identify.velocity'])
    if v_peak > MAX_VELOCITY_RATIO * v:
        # Keep the travel, lower the amplitude: the response must not reverse the move.
        fraction = settings['identify.peak_fraction'] * MAX_VELOCITY_RATIO * v / v_peak
        if fraction < 0.1 * settings['identify.peak_fraction']:
            raise IdentificationError(
                f'the excitation would move the stage at up to {v_peak * 1e3:.3g} mm/s on '
                'the nominal model, ten times more than identify.velocity allows (the move '
                'would reverse and friction distort the FRF): raise identify.velocity')
        settings = {**settings, 'identify.peak_fraction': fraction}
        plans = plan_excitations(settings, ts, start, getattr(backend, 'u_max', None))
    records = []
    for j, plan in enumerate(plans):
        rec = backend.run_excitation(plan.r, plan.f)
        for _ in range(EXCITATION_RETRIES):
            if not _aborted_late(rec):
                break
            # The wall clock stalled the loop (the aborted record has late commands): the
            # controller homes and the same excitation runs again.
            rec = backend.run_excitation(plan.r, plan.f)
        records.append(rec)
        if progress is not None:
            progress(j, rec)
    t0 = time.perf_counter()
    loop = int(getattr(backend, 'delay_samples', 0))
    # The drive may add up to MAX_DRIVE_DELAY samples to the loop delay d.
    options = {'max_modes': int(settings['identify.max_modes']),
               'max_fit_error': settings['identify.max_fit_error'],
               'min_delay': loop, 'max_delay': loop + MAX_DRIVE_DELAY}
    design = plans[0].design
    records_used, est = records, None
    late = sum(int(np.count_nonzero(rec.u_applied != rec.u)) for rec in records)
    try:
        if late:
            records_used = _on_time_records(records, design, model, gains, ts, loop, options)
        est = estimate_frf(design, records_used)
        result = fit_nominal_model(est, model.motor_constant, **options)
    except IdentificationError as err:
        if late:  # say so: the reason may be the correction, not the machine
            total = sum(rec.signals.shape[1] for rec in records)
            err = IdentificationError(
                f'{err} ({100 * late / total:.3g} % of the excitation commands came late '
                '(realtime); their correction needs a nominal model close to the machine)')
        if est is not None:
            err.frf = est   # the measurement stands; the model form does not fit it
        raise err
    result.full_frf = est   # the whole measured band, for the robustness filter
    # The identified loop (its whole delay, loop and drive, is in the fitted model).
    result.force_ripple = estimate_force_ripple(
        design, records, replace(result.nominal_model(), servo_rate_hz=1.0 / ts), gains)
    result.seconds = time.perf_counter() - t0
    return result


#: Runs again of an excitation trial that aborted with late commands in it (realtime:
#: a stall of the machine's loop, not the excitation; seen once in 3 realtime reproduces
#: on the 2-core VM, 5.2 % of the commands late). An abort without late commands is the
#: excitation's own and refuses the identification as before.
EXCITATION_RETRIES = 2


def _aborted_late(rec):
    """Tell whether a record was aborted and has commands that came late."""
    return bool(rec.meta.get('aborted')) and bool(np.any(rec.u_applied != rec.u))


#: Passes of the late-command correction: each corrects with the model the previous one fitted.
LATE_PASSES = 3


def _on_time_records(records, design, model, gains, ts, loop, options):
    """
    Return the records corrected for their late commands (loop delay ``loop``).

    The first correction uses ``model``; each of the next ``LATE_PASSES - 1``
    uses the model fitted (without the refusals of SNR and misfit, which the
    final fit applies) on the records the previous one corrected.
    """
    relaxed = dict(options, min_snr=0.0, max_fit_error=math.inf)
    for j in range(LATE_PASSES):
        sp = ProcessSensitivity.from_nominal(replace(model, servo_rate_hz=1.0 / ts), gains, loop)
        fixed = [on_time_record(rec, sp, gains) for rec in records]
        if j == LATE_PASSES - 1:
            break
        fit = fit_nominal_model(estimate_frf(design, fixed), model.motor_constant, **relaxed)
        model = replace(fit.nominal_model(), delay_samples=max(fit.delay_samples - loop, 0))
    return fixed


def robustness_filter_for(identification, model, gains, wf_relative, margin, k_std):
    """
    Design the NOILC robustness filter from an identified FRF.

    Parameters
    ----------
    identification : IdentificationResult or FrfEstimate
        Its measured FRF and standard deviation.
    model : wirebonder_ff.core.nominal.NominalModel
        The learner's model (SP_hat), at the servo rate.
    gains : wirebonder_ff.core.feedback.PidGains
        Controller gains.
    wf_relative : float
        The NOILC weight in use.
    margin, k_std : float
        ``ilc.robust_margin`` and ``ilc.robust_k_std``.

    Returns
    -------
    wirebonder_ff.core.robustness.RobustnessFilter
        See :func:`~wirebonder_ff.core.robustness.design_robustness_filter`.

    """
    return design_robustness_filter(identification, model, gains, wf_relative, k_std=k_std,
                                    margin=margin)


def identification_state(result):
    """
    Return the FRF and fit of an identification as ``(array, header)`` for persistence.

    The array has the rows frequency [Hz], Re/Im of the measured FRF [m/A], its
    standard deviation, Re/Im of the model's FRF; the header is
    :meth:`IdentificationResult.as_dict` plus what rebuilds the result.
    """
    arr = np.vstack([result.frequencies, result.frf.real, result.frf.imag, result.frf_std,
                     result.model_frf.real, result.model_frf.imag])
    header = {**result.as_dict(), 'motor_constant': float(result.motor_constant),
              'sample_time': float(result.sample_time),
              'delay_samples': int(result.delay_samples),
              'chi2': float(result.chi2) if math.isfinite(result.chi2) else None,
              'parameter_std': dict(result.parameter_std)}
    return arr, header


def identification_from_state(arr, header):
    """
    Rebuild an IdentificationResult written by :func:`identification_state`.

    Raises
    ------
    ValueError
        If the array does not have the six rows.

    """
    arr = np.asarray(arr, dtype=float)
    if arr.ndim != 2 or arr.shape[0] != 6:
        raise ValueError(f'state: the identification FRF has shape {arr.shape}, expected '
                         '(6, lines)')
    chi2 = header.get('chi2')
    return IdentificationResult(
        mass_over_kf=float(header['mass_over_kf']),
        damping_over_kf=float(header['damping_over_kf']),
        flex_modes=[(float(m['frequency_hz']), float(m['damping']))
                    for m in header.get('flex_modes', [])],
        fit_error=float(header['fit_error']), frequencies=arr[0],
        frf=arr[1] + 1j * arr[2], frf_std=arr[3], model_frf=arr[4] + 1j * arr[5],
        motor_constant=float(header['motor_constant']),
        sample_time=float(header['sample_time']),
        chi2=math.nan if chi2 is None else float(chi2),
        seconds=float(header.get('seconds', 0.0)),
        delay_samples=int(header.get('delay_samples', 0)),
        current_loop_hz=float(header.get('current_loop_hz', 0.0)),
        parameter_std=dict(header.get('parameter_std') or {}),
        force_ripple=RippleEstimate.from_dict(header['force_ripple'])
        if header.get('force_ripple') else None)
