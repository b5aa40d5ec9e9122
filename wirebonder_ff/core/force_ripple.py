"""
The force ripple's period read off the excitation trials of the identification.

A motor constant that varies with position, ``Kf (1 + a sin(2 pi p / P +
phase))`` (the plant physics ``force_ripple.*``), acts on the identification's
excitation trials (:mod:`.identify_run`) as an input disturbance
``delta_u = a sin(2 pi p / P + phase) u`` [A]: the multisine current modulated by
the position of a constant-velocity move. The training task of the fit often
travels less than a period (10 mm for a 20 mm pole pitch), which leaves the
period poorly determined there (:func:`~.feedforward_models.with_ripple_period`);
the excitation moves at a constant speed over ``identify.velocity x 2 s`` each
way (30 mm at the defaults), so it sees one or more whole periods.

Why the estimate holds
----------------------
The multisine and the loop are periodic in time with the excitation's period
``Np Ts``; the ripple is periodic in position, and the position advances by
``v Np Ts`` (7.5 mm at the defaults) per period, so its effect differs from one
period to the next. :func:`estimate_force_ripple` keeps only that part: the
*non-periodic* part of the error e over the analysed periods (e minus its mean
over them, per record), which the linear loop, its model error and the
stationary noise do not reach except through the noise itself. For a trial
period P it regresses that part on the non-periodic part of

- ``SP_hat (sin(2 pi p / P) u)`` and ``SP_hat (cos(2 pi p / P) u)`` (the
  ripple's gains ``a cos(phase)``, ``a sin(phase)``; SP_hat is the loop of the
  identified nominal model, the process sensitivity from an input disturbance
  to e up to its sign), and
- the same two through the difference of SP_hat with a 5 % heavier model
  (:data:`MASS_STEP`): the ripple's mean over the travel biases the
  identified m/Kf by up to ``a``, and the closed loop's shape with it. Without
  these the period came out 2 % short on a 5 % / 40 mm ripple (0.03 % with
  them; the truth's own loop 0.5 %),

with the position p of the record's ``y`` taken at the sample where the command
acts (shifted by the model's input delay), u the applied command. Both records
(out and back) share the ripple. Commands that came late (realtime: the plant
held the previous one) are an input perturbation ``u_applied - u`` that is not
periodic either: its response through the same two loops is regressed too (on
the raw records; without it they hide a 2 % ripple, and their on-time
correction through SP_hat alone left a residue: the realtime combined plant
explained 0.58 with it, 0.64 now). The period is the minimiser of the
residual over a log-spaced grid of :data:`GRID_POINTS` periods between
:data:`PERIOD_RANGE` times the travel, refined by a bounded scalar search
(:func:`~.shape_search.search_scalar`).

A ripple counts as found (:attr:`RippleEstimate.found`) when it explains at
least :data:`LEAST_EXPLAINED` (0.3) of the non-periodic error's energy and its
amplitude is at least :data:`LEAST_AMPLITUDE` (0.1 %). On the test plants of
``plant_variants`` (34 plants, offline) the ripple plants explain 0.86-0.998 of
it and all others at most 0.14 (a drive delay of 2 samples, amplitude 0.009 %;
0.03 or less otherwise); realtime it is lower (the combined plant: 0.64 of
what the late commands' response leaves; the default plant 0.016).
A period whose ripple advances by a whole number of periods per excitation
period (``v Np Ts / P`` an integer: 7.5 mm, 3.75 mm, ... at the defaults) is
periodic in time too and invisible here: its regressors vanish, it explains
nothing, the ripple is not found and the fit estimates the period from the
training trials as before.

Array convention: signals are 1-D arrays over samples, shape ``(N,)``.
"""

from dataclasses import dataclass, replace
import math

import numpy as np

from .sensitivity import ProcessSensitivity
from .shape_search import search_scalar

__all__ = ['RippleEstimate', 'estimate_force_ripple', 'GRID_POINTS', 'PERIOD_RANGE',
           'LEAST_EXPLAINED', 'LEAST_AMPLITUDE', 'MASS_STEP']

#: Searched periods relative to the excitation's travel (one way) [-].
PERIOD_RANGE = (1.0 / 30.0, 2.0)

#: Log-spaced grid points of the period search (2.1 % apart over PERIOD_RANGE).
GRID_POINTS = 200

#: Least share of the non-periodic error's energy a found ripple explains [-]. Offline the
#: ripple plants explain 0.86-0.998, the others at most 0.14 (with a negligible amplitude);
#: realtime it is lower (the combined plant: 0.64 of what the late commands leave).
LEAST_EXPLAINED = 0.3

#: Least relative amplitude a of a found ripple [-].
LEAST_AMPLITUDE = 1e-3

#: Relative step of the nominal mass whose loop difference absorbs the model error [-].
MASS_STEP = 0.05


@dataclass
class RippleEstimate:
    """
    A force ripple ``Kf (1 + a sin(2 pi p / P + phase))`` seen in the excitation.

    Attributes
    ----------
    period : float
        P [m].
    amplitude : float
        a [-].
    phase : float
        phase [rad], in ``(-pi, pi]``; the sign convention of the plant's
        ``force_ripple.phase``.
    explained : float
        Share of the non-periodic error's energy the ripple explains [-] (of
        what the late commands' response leaves of it).
    period_std : float
        Standard deviation of P [m] from the curvature of the residual in P with
        the residual taken as white (an underestimate when it is coloured).
    travel : float
        Travel of the excitation, one way [m].
    found : bool
        Whether the ripple is real enough to give the fit its period.

    """

    period: float
    amplitude: float
    phase: float
    explained: float
    period_std: float
    travel: float
    found: bool

    def as_dict(self):
        """Return the results.json entry ``identification.force_ripple`` (std None: infinite)."""
        return {'period': float(self.period), 'amplitude': float(self.amplitude),
                'phase': float(self.phase), 'explained': float(self.explained),
                'period_std': float(self.period_std) if math.isfinite(self.period_std)
                else None, 'travel': float(self.travel),
                'found': bool(self.found)}

    @classmethod
    def from_dict(cls, data):
        """Rebuild an estimate from :meth:`as_dict` (persisted state)."""
        return cls(period=float(data['period']), amplitude=float(data['amplitude']),
                   phase=float(data['phase']), explained=float(data['explained']),
                   period_std=math.inf if data['period_std'] is None
                   else float(data['period_std']), travel=float(data['travel']),
                   found=bool(data['found']))


def _non_periodic(x, start, period_samples, periods):
    """Return x over the analysed periods minus its mean over them, shape ``(periods Np,)``."""
    seg = x[start:start + periods * period_samples].reshape(periods, period_samples)
    return (seg - seg.mean(axis=0)).ravel()


class _Regression:
    """The least-squares problem of one period; see the module docstring."""

    def __init__(self, design, records, model, gains):
        ts = design.sample_time
        model = replace(model, servo_rate_hz=1.0 / ts)
        self.loops = [ProcessSensitivity.from_nominal(model, gains),
                      ProcessSensitivity.from_nominal(
                          replace(model, mass=model.mass * (1.0 + MASS_STEP)), gains)]
        self.window = (design.transient_samples, design.period_samples, design.periods)
        d = int(model.delay_samples)
        self.signals, late = [], []
        for rec in records:
            p = np.asarray(rec.y, dtype=float)
            if d:
                p = np.concatenate([p[d:], np.full(d, p[-1])])  # where u_k acts
            applied = np.asarray(rec.u_applied, dtype=float)
            self.signals.append((p, applied))
            late.append(applied - np.asarray(rec.u, dtype=float))
        # Late commands (realtime: the plant held the previous one) are an input
        # perturbation u_applied - u, non-periodic too: its response through both loops.
        self.late = [np.column_stack(self._responses(x)) for x in late] \
            if any(np.any(x) for x in late) else None
        self.target = np.concatenate([_non_periodic(np.asarray(rec.e, dtype=float),
                                                    *self.window) for rec in records])
        # What a ripple may explain: the non-periodic energy the late commands leave.
        res = self.target
        if self.late is not None:
            a = np.vstack(self.late)
            res = self.target - a @ np.linalg.lstsq(a, self.target, rcond=None)[0]
        self.energy = float(res @ res)

    def _responses(self, x):
        """Return the non-periodic parts of ``SP_hat x`` and of the heavy loop's difference."""
        base, heavy = (loop.apply(x) for loop in self.loops)
        return [_non_periodic(base, *self.window), _non_periodic(heavy - base, *self.window)]

    def solve(self, period):
        """Return ``(residual energy, gains)`` at a period [m]; gains 0 and 2: sin, cos."""
        blocks = []
        for j, (p, u) in enumerate(self.signals):
            k = 2.0 * math.pi * p / period
            cols = self._responses(np.sin(k) * u) + self._responses(np.cos(k) * u)
            if self.late is not None:
                cols += list(self.late[j].T)
            blocks.append(np.column_stack(cols))
        a = np.vstack(blocks)
        c, *_ = np.linalg.lstsq(a, self.target, rcond=None)
        res = self.target - a @ c
        return float(res @ res), c


def estimate_force_ripple(design, records, model, gains):
    """
    Estimate a force ripple's period, amplitude and phase from excitation records.

    Parameters
    ----------
    design : wirebonder_ff.core.excitation.ExcitationDesign
        The plan of the trials (all records share its multisine and timing).
    records : list of wirebonder_ff.core.trials.TrialRecord
        The excitation trials (out and back) as measured, late commands and
        all; rows y [m], e [m], u [A], u_applied [A].
    model : wirebonder_ff.core.nominal.NominalModel
        The identified nominal model, with the whole input delay (loop and drive).
    gains : wirebonder_ff.core.feedback.PidGains
        Feedback gains of the trials.

    Returns
    -------
    RippleEstimate
        The best period's estimate; ``found`` tells whether it is a ripple.

    Raises
    ------
    ValueError
        If there are no records, a record is shorter than the design or the
        stage did not move.

    """
    if not records:
        raise ValueError('no excitation records to estimate a force ripple from')
    n = design.transient_samples + design.periods * design.period_samples
    for rec in records:
        if rec.signals.shape[1] < n:
            raise ValueError(f'an excitation record has {rec.signals.shape[1]} samples, the '
                             f'design needs {n}')
    travel = max(float(np.ptp(rec.y)) for rec in records)
    problem = _Regression(design, records, model, gains)
    if problem.energy <= 0.0:
        return RippleEstimate(0.0, 0.0, 0.0, 0.0, math.inf, travel, False)
    period, _ = search_scalar(lambda p: problem.solve(p)[0], travel, PERIOD_RANGE,
                              GRID_POINTS, xatol=1e-6)
    cost, c = problem.solve(period)
    # The loop maps an input disturbance to -e: e = ... - SP_hat delta_u.
    c_sin, c_cos = -c[0], -c[2]
    amplitude = math.hypot(c_sin, c_cos)
    explained = 1.0 - cost / problem.energy
    step = 1e-3
    curvature = (problem.solve(period * math.exp(step))[0] - 2.0 * cost
                 + problem.solve(period * math.exp(-step))[0]) / step ** 2
    dof = max(problem.target.size - c.size - 1, 1)   # the gains and the period
    std = period * math.sqrt(2.0 * cost / dof / curvature) if curvature > 0.0 else math.inf
    found = explained >= LEAST_EXPLAINED and amplitude >= LEAST_AMPLITUDE
    return RippleEstimate(period=float(period), amplitude=float(amplitude),
                          phase=float(math.atan2(c_cos, c_sin)), explained=float(explained),
                          period_std=float(std), travel=travel, found=bool(found))
