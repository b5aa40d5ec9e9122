"""
The servo controller: feedback plus feedforward, one encoder sample at a time.

:class:`ServoController` is the per-sample code the ``controller`` node runs (and
:func:`~wirebonder_ff.core.trials.run_trial` offline): feedback plus
feedforward, the actuator limit, rejection of bad encoder samples, homing before
a trial and the safe abort. Every sample goes through one of five phases
(:class:`ServoPhase`): a non-finite reading is *rejected*; otherwise the
command is *ramped* to zero after an abort, the stage is *homed* to a trial's
start, *held* at the last reference value between trials, or the trial is
*tracked* and recorded.
"""

from dataclasses import dataclass
import enum
import math

import numpy as np

from .reference import homing_reference
from .trials import TrialRecord

__all__ = ['HomingSpec', 'ServoPhase', 'ServoController']


@dataclass(frozen=True)
class HomingSpec:
    """
    How the controller brings the stage back to a trial's start (after an abort).

    Attributes
    ----------
    sample_time : float
        Ts [s].
    threshold : float
        Home when the stage is farther than this from ``r[0]`` [m].
    acceleration : float
        Peak acceleration of the homing move [m/s^2].
    settle : float
        Rest at the start before the trial is recorded [s].

    """

    sample_time: float
    threshold: float = 2e-4
    acceleration: float = 5.0
    settle: float = 0.05


class ServoPhase(enum.Enum):
    """
    The phases of :meth:`ServoController.step`.

    Attributes
    ----------
    REJECT
        A non-finite reading, in any phase: the last command is held (and, while
        tracking, the sample recorded as rejected); the phase does not change.
    RAMP
        After an abort: the command ramps to zero over ``ramp_samples``, then the
        controller holds where the stage is.
    HOME
        Before a trial that starts away from the stage: feedback only along an
        unrecorded homing move to ``r[0]``.
    HOLD
        Between trials: feedback only, at the last reference value.
    TRACK
        A trial sample: feedback plus feedforward, recorded.

    """

    REJECT = 'reject'
    RAMP = 'ramp'
    HOME = 'home'
    HOLD = 'hold'
    TRACK = 'track'


class ServoController:
    """
    Feedback plus feedforward, one sample at a time.

    Between trials the controller regulates at the last reference value with no
    feedforward (``step`` with no trial active), after an aborted trial where the
    stage was when the abort ramp ended. :meth:`begin_trial` takes the
    whole reference and feedforward (computed at the trial boundary);
    :meth:`step` then allocates nothing: it reads Python lists and writes into
    preallocated record arrays.

    Parameters
    ----------
    feedback : wirebonder_ff.core.feedback.DiscreteFeedback
        The feedback controller C.
    u_max : float
        Actuator limit [A]: every command is clipped to ``[-u_max, u_max]``.
    error_limit : float
        Tracking error beyond which a trial is aborted [m].
    ramp_samples : int
        Length of the ramp that brings the command to zero after an abort; then
        the controller regulates where the stage is (bumpless, integrator reset).
    homing : HomingSpec, optional
        Homing before a trial whose start is farther than ``homing.threshold``
        from where the stage is (after an abort): an unrecorded feedback-only
        move back to ``r[0]`` (:func:`~wirebonder_ff.core.reference.homing_reference`),
        then the trial. None: no homing.
    delay_samples : int
        The loop delay d (``servo.delay_samples``): the current the plant reports
        with sample k was applied in place of the command of sample k - 1 - d,
        recorded in the ``u_applied`` row.

    """

    def __init__(self, feedback, u_max, error_limit=math.inf, ramp_samples=40, homing=None,
                 delay_samples=0):
        if not (math.isfinite(u_max) and u_max > 0.0):
            raise ValueError(f'u_max = {u_max!r} must be finite and > 0')
        if not (error_limit > 0.0):
            raise ValueError(f'error_limit = {error_limit!r} must be > 0')
        self.feedback = feedback
        self.u_max = float(u_max)
        self.error_limit = float(error_limit)
        self.ramp_samples = max(int(ramp_samples), 1)
        self.hold_position = 0.0
        self.last_command = 0.0
        self.last_measurement = 0.0
        self.rejected_total = 0
        self._r = []
        self._f = []
        self._k = 0
        self._n = 0
        self._record = None
        self._meta = {}
        self._ramp = 0
        self._ramp_from = 0.0
        self.homing = homing
        self.previous_measurement = 0.0
        self._home = []
        self._home_k = 0
        self._coasting = False
        self.delay_samples = int(delay_samples)
        self._track_k = None  # trial sample of the last step, when it tracked
        self._feedback_term = 0.0  # C e of that step [A]

    def continue_from(self, previous):
        """
        Take over the loop state of the controller this one replaces.

        For a reconfiguration at a trial boundary (new gains or limits): the
        position held, the last command and measurements and the count of
        rejected samples carry over, and the feedback state where the new
        feedback has the same order, so the change is bumpless.

        Parameters
        ----------
        previous : ServoController
            The controller so far (not in a trial).

        """
        self.hold_position = previous.hold_position
        self.last_command = previous.last_command
        self.last_measurement = previous.last_measurement
        self.previous_measurement = previous.previous_measurement
        self.rejected_total = previous.rejected_total
        if len(previous.feedback.state) == len(self.feedback.state):
            self.feedback.state = previous.feedback.state

    # -- state ---------------------------------------------------------------------
    @property
    def active(self):
        """Tell whether a trial (its homing or its abort ramp) is running."""
        return self._home_k < len(self._home) or self._k < self._n or self._ramp > 0

    @property
    def homing_active(self):
        """Tell whether the stage is being brought back to the trial's start."""
        return self._home_k < len(self._home)

    @property
    def phase(self):
        """
        Tell the phase the next finite encoder reading goes through.

        Returns
        -------
        ServoPhase
            ``RAMP``, ``HOME``, ``HOLD`` or ``TRACK`` (a non-finite reading is
            ``REJECT`` in any of them).

        """
        if self._ramp > 0:
            return ServoPhase.RAMP
        if self._home_k < len(self._home):
            return ServoPhase.HOME
        if self._k >= self._n:
            return ServoPhase.HOLD
        return ServoPhase.TRACK

    @property
    def sample_in_trial(self):
        """Index of the next trial sample."""
        return self._k

    @property
    def recording(self):
        """Tell whether the next sample goes into the trial record."""
        return self._k < self._n and not self.homing_active

    def trial_sample(self, k):
        """
        Return sample ``k`` of the running trial (for monitoring).

        Parameters
        ----------
        k : int
            Trial sample index, ``0 <= k <`` the trial's length.

        Returns
        -------
        tuple of float
            ``(r_k, e_k, f_k)``: reference [m], recorded tracking error [m] (0 if
            the record was handed over) and feedforward [A].

        """
        e_k = float(self._record[2, k]) if self._record is not None else 0.0
        return self._r[k], e_k, self._f[k]

    # -- trials --------------------------------------------------------------------
    def begin_trial(self, r, f, meta=None):
        """
        Arm a trial.

        Parameters
        ----------
        r, f : numpy.ndarray
            Reference [m] and feedforward [A], shape ``(N,)``, finite.
        meta : dict, optional
            Metadata copied into the record.

        """
        if self.active:
            raise RuntimeError('a trial is already running')
        r = np.asarray(r, dtype=float)
        f = np.asarray(f, dtype=float)
        if r.ndim != 1 or r.shape != f.shape or r.size == 0:
            raise ValueError('r and f must be 1-D of equal, nonzero length')
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(f))):
            raise ValueError('r and f must be finite')
        self._r = r.tolist()
        self._f = f.tolist()
        self._n = r.size
        self._k = 0
        self._record = np.zeros((6, r.size))
        self._record[0] = r
        self._record[3] = f
        self._record[5] = np.nan  # u_applied: filled from the plant's reports
        self._meta = dict(meta or {})
        self._meta.update(samples=int(r.size), rejected=0, lost=0, late=0, aborted=False,
                          saturated=0, homing_samples=0, lost_at=[])
        self._home, self._home_k = [], 0
        h = self.homing
        if h is not None and abs(self.last_measurement - r[0]) > h.threshold:
            velocity = (self.last_measurement - self.previous_measurement) / h.sample_time
            home = homing_reference(self.last_measurement, velocity, float(r[0]),
                                    h.sample_time, h.acceleration, h.settle)
            self._home = home.tolist()
            self._meta.update(homing_samples=len(self._home),
                              homed_from=float(self.last_measurement))

    def take_record(self):
        """
        Hand over the record of the finished trial (truncated if it was aborted).

        Returns
        -------
        TrialRecord
            The trial, or None if no trial has finished since the last call.

        """
        if self._record is None or self.active:
            return None
        signals = self._record[:, :self._n]
        unknown = np.isnan(signals[5])  # no report (the trial's end, lost samples)
        signals[5, unknown] = signals[4, unknown]
        self._record = None
        return TrialRecord(signals=signals, meta=self._meta)

    # -- the servo step ------------------------------------------------------------
    def step(self, y, applied=None):
        """
        Compute the command for one encoder sample.

        Parameters
        ----------
        y : float
            Encoder reading y_k [m]. A non-finite reading is rejected: the last
            command is held and the sample counted.
        applied : float, optional
            The current the plant reports it applied over ``[t_k-1, t_k]`` [A]: in
            place of the command of trial sample k - 1 - d; recorded in
            ``u_applied``, and that sample counted late where it differs.

        Returns
        -------
        float
            Command u_k [A], finite and within ``u_max``.

        """
        if applied is not None and self._record is not None:
            self._note_applied(applied)
        self._track_k = None
        y = float(y)
        if not math.isfinite(y):
            return self._step_reject()
        self.previous_measurement, self.last_measurement = self.last_measurement, y
        if self._coasting:  # after coast(): catch the stage where it is (bumpless)
            self._coasting = False
            self.hold_position = y
            self.feedback.reset()
        phase = self.phase
        if phase is ServoPhase.TRACK:
            return self._step_track(y)
        if phase is ServoPhase.HOLD:
            return self._step_hold(y)
        if phase is ServoPhase.HOME:
            return self._step_home(y)
        return self._step_ramp(y)

    def _note_applied(self, applied):
        if self._k >= self._n or self._home_k < len(self._home):
            return
        j = self._k - 1 - self.delay_samples
        if j >= 0 and math.isfinite(applied):
            rec = self._record
            rec[5, j] = applied
            if applied != rec[4, j]:
                self._meta['late'] += 1

    def _step_reject(self):
        self.rejected_total += 1
        if self._home_k < len(self._home):  # homing: hold, record nothing
            self._home_k += 1
            return self.last_command
        if self._k < self._n:
            rec = self._record
            k = self._k
            rec[1, k] = self.last_measurement
            rec[2, k] = self._r[k] - self.last_measurement
            rec[4, k] = self.last_command
            self._meta['rejected'] += 1
            self._k += 1
        return self.last_command

    def _step_ramp(self, y):
        self._ramp -= 1
        u = self._ramp_from * self._ramp / self.ramp_samples
        self.last_command = u
        if self._ramp == 0:  # catch the stage where it is: regulate there
            self.hold_position = y
            self.feedback.reset()
        return u

    def _step_home(self, y):
        r_k = self._home[self._home_k]
        self._home_k += 1
        e = r_k - y
        u, _ = self._limit(self.feedback.update(e))
        self.hold_position = r_k
        self.last_command = u
        if abs(e) > self.error_limit:
            self._meta['abort_reason'] = ('homing: tracking error beyond error_limit on '
                                          'the way back to the start')
            self._home_k = len(self._home)
            self._abort(u)
        return u

    def _step_hold(self, y):
        u, _ = self._limit(self.feedback.update(self.hold_position - y))
        self.last_command = u
        return u

    def _step_track(self, y):
        k = self._k
        r_k = self._r[k]
        e = r_k - y
        fb = self.feedback.update(e)
        u, sat = self._limit(fb + self._f[k])
        self._track_k, self._feedback_term = k, fb
        rec = self._record
        rec[1, k] = y
        rec[2, k] = e
        rec[4, k] = u
        if sat:
            self._meta['saturated'] += 1
        self._k = k + 1
        self.hold_position = r_k
        self.last_command = u
        if abs(e) > self.error_limit:
            self._track_k = None
            self._abort(u)
        return u

    def continuation(self, out):
        """
        Fill ``out`` with the commands for the next samples, should no reading come.

        ``out[i]`` is for ``i + 1`` samples after the last step: while tracking,
        the feedback term of the last step held and the feedforward followed,
        ``clip(C e_k + f[k + 1 + i])`` (f past the trial's end: its last value);
        otherwise the last command held. The plant applies it to a sample whose
        command is late (realtime), so that only the feedback is held, not the
        feedforward of a sample the trial has passed.

        Parameters
        ----------
        out : list of float or numpy.ndarray
            Filled in place [A], its length the continuation's.

        """
        k = self._track_k
        if k is None or self._k != k + 1:
            for i in range(len(out)):
                out[i] = self.last_command
            return
        f, fb, last = self._f, self._feedback_term, len(self._f) - 1
        for i in range(len(out)):
            out[i] = self._limit(fb + f[min(k + 1 + i, last)])[0]

    def _limit(self, u):
        if u > self.u_max:
            return self.u_max, True
        if u < -self.u_max:
            return -self.u_max, True
        return u, False

    # -- counting and ending -------------------------------------------------------
    def count_late(self):
        """Count a recorded sample (``recording`` before its step) answered too late."""
        if self._record is not None:
            self._meta['late'] += 1

    def count_lost(self, n):
        """
        Count encoder samples of the running trial that never arrived.

        They keep their places in the record (so it stays aligned with the
        plant's time): y held, the command held (what the plant applies without
        a new one), indices in ``meta['lost_at']``. A trial whose last samples
        were lost ends here (``active`` turns false).
        """
        if self._k < self._n and not self.homing_active:
            n = min(int(n), self._n - self._k)
            self._meta['lost'] += n
            rec = self._record
            for k in range(self._k, self._k + n):
                rec[1, k] = self.last_measurement
                rec[2, k] = self._r[k] - self.last_measurement
                rec[4, k] = self.last_command
                self._meta['lost_at'].append(k)
            self._k += n

    def stall(self, reason='stalled: no encoder samples (is the plant running?)'):
        """
        End the running trial now, without the abort ramp.

        Parameters
        ----------
        reason : str
            ``meta['abort_reason']``: by default its encoder samples stopped
            coming; the controller also ends a trial this way when the plant was
            restarted under it.

        """
        if self.active:
            self._meta['abort_reason'] = reason
            self._home_k = len(self._home)
            self._abort(self.last_command)
            self._ramp = 0
            self.last_command = 0.0
            self.hold_position = self.last_measurement

    def abort(self, reason):
        """End the running trial now for ``reason``: the command ramps to zero."""
        if self.active and not self._meta.get('aborted'):
            self._meta['abort_reason'] = reason
            self._home_k = len(self._home)
            self._abort(self.last_command)

    def coast(self, y=math.nan):
        """
        Answer a sample without using its reading for control (its source is in doubt).

        The command ramps to zero (over ``ramp_samples`` answered samples, or
        finishes the abort ramp under way) and stays at zero; the next
        :meth:`step` catches the stage where it is then (bumpless).

        Parameters
        ----------
        y : float, optional
            The reading [m]. A finite one is kept as the last measurement (not
            fed back): the stage moves on while the command ramps down, and a
            trial begun before the next :meth:`step` decides on homing from
            where it went (a wrong reading there makes at worst a homing move
            that aborts at ``error_limit``).

        Returns
        -------
        float
            Command [A].

        """
        y = float(y)
        self._track_k = None
        if math.isfinite(y):
            self.previous_measurement, self.last_measurement = self.last_measurement, y
        if self._ramp == 0 and not self._coasting and self.last_command != 0.0:
            self._ramp, self._ramp_from = self.ramp_samples, self.last_command
        self._coasting = True
        u = 0.0
        if self._ramp > 0:
            self._ramp -= 1
            u = self._ramp_from * self._ramp / self.ramp_samples
        self.last_command = u
        self.feedback.reset()
        return u

    def _abort(self, u):
        self._track_k = None
        self._meta.setdefault('abort_reason', 'tracking error beyond error_limit')
        self._meta['aborted'] = True
        self._meta['samples_run'] = self._k
        self._n = self._k
        self._ramp = self.ramp_samples
        self._ramp_from = u
        self.feedback.reset()
