"""
The servo controller and the closed-loop trial simulation.

:class:`ServoController` is the per-sample code the ``controller`` node runs:
feedback plus feedforward, the actuator limit, rejection of bad encoder samples
and the safe abort. :func:`run_trial` closes the loop with the
:class:`~wirebonder_ff.core.plant.HammersteinPlant` sample by sample, in the
same order as the node set in lockstep (the plant's reading ``y_k``, the
controller's ``u_k``, the plant's advance to ``k + 1``), so the offline core and
the nodes produce the same trials for the same seed.
"""

import math
from dataclasses import dataclass, field

import numpy as np

from .reference import homing_reference
from .wiener import feedforward_basis, feedforward_operator, wiener_feedforward

__all__ = ['FEEDFORWARD_MODES', 'FeedforwardSpec', 'compute_feedforward', 'TrialRecord',
           'HomingSpec', 'ServoController', 'run_trial', 'ClosedLoop']

FEEDFORWARD_MODES = ('none', 'linear', 'wiener', 'ilc')


@dataclass(frozen=True)
class FeedforwardSpec:
    """
    What feedforward a trial uses.

    Attributes
    ----------
    mode : str
        ``none`` | ``linear`` (``F(theta) r``) | ``wiener`` (``h(F(theta) r, phi)``) |
        ``ilc`` (a learned signal).
    theta : tuple of float
        ``(theta1, theta2)`` [A s/m, A s^2/m].
    phi : float
        Saturation parameter [A] for ``wiener``.
    signal : tuple of float
        The learned f [A] for ``ilc``, one value per trial sample.

    """

    mode: str = 'none'
    theta: tuple = (0.0, 0.0)
    phi: float = 10.0
    signal: tuple = ()

    def __post_init__(self):
        """Validate; raise ``ValueError`` naming the bad field."""
        if self.mode not in FEEDFORWARD_MODES:
            raise ValueError(f'feedforward.mode = {self.mode!r} must be one of '
                             f'{", ".join(FEEDFORWARD_MODES)}')
        theta = tuple(float(v) for v in self.theta)
        if len(theta) != 2 or not all(math.isfinite(v) for v in theta):
            raise ValueError(f'feedforward.theta = {list(self.theta)} must be 2 finite values')
        object.__setattr__(self, 'theta', theta)
        if not (math.isfinite(self.phi) and self.phi > 0.0):
            raise ValueError(f'feedforward.phi = {self.phi!r} must be finite and > 0')


def compute_feedforward(spec, r, sample_time):
    """
    Compute the feedforward signal of a trial.

    Parameters
    ----------
    spec : FeedforwardSpec
        Mode and parameters.
    r : numpy.ndarray
        Reference [m], shape ``(N,)``.
    sample_time : float
        Ts [s].

    Returns
    -------
    f : numpy.ndarray
        Feedforward [A], shape ``(N,)``, finite.
    clipped : int
        Samples clipped by the atanh domain guard (``wiener``).

    """
    n = len(r)
    if spec.mode == 'none':
        return np.zeros(n), 0
    if spec.mode == 'ilc':
        f = np.asarray(spec.signal, dtype=float)
        if f.shape != (n,):
            raise ValueError(f'feedforward.signal has {f.size} samples, the task {n}')
        if not np.all(np.isfinite(f)):
            raise ValueError('feedforward.signal must be finite')
        return f.copy(), 0
    basis = feedforward_basis(r, sample_time)
    if spec.mode == 'linear':
        return feedforward_operator(spec.theta, basis), 0
    return wiener_feedforward(spec.theta, spec.phi, basis)


@dataclass
class TrialRecord:
    """
    One trial: signals (rows r, y, e, f, u; shape ``(5, N)``) and metadata.

    Attributes
    ----------
    signals : numpy.ndarray
        ``[r, y, e, f, u]`` [m, m, m, A, A].
    meta : dict
        ``trial_id``, ``task_id``, ``samples``, ``rejected`` (bad encoder samples),
        ``lost`` (encoder samples that never arrived, realtime), ``aborted``
        (error limit or stall; ``abort_reason``), ``clipped`` (feedforward samples
        at the atanh domain guard), ``saturated`` (samples at u_max).

    """

    signals: np.ndarray
    meta: dict = field(default_factory=dict)

    ROWS = ('r', 'y', 'e', 'f', 'u')

    def __getattr__(self, name):
        """Rows by name: ``record.e`` is ``record.signals[2]``."""
        if name in TrialRecord.ROWS:
            return self.signals[TrialRecord.ROWS.index(name)]
        raise AttributeError(name)

    @property
    def rms_error(self):
        """Root-mean-square tracking error [m]."""
        e = self.signals[2]
        return float(np.sqrt(np.mean(e * e)))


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

    """

    def __init__(self, feedback, u_max, error_limit=math.inf, ramp_samples=40, homing=None):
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

    @property
    def active(self):
        """Tell whether a trial (its homing or its abort ramp) is running."""
        return self._home_k < len(self._home) or self._k < self._n or self._ramp > 0

    @property
    def homing_active(self):
        """Tell whether the stage is being brought back to the trial's start."""
        return self._home_k < len(self._home)

    @property
    def sample_in_trial(self):
        """Index of the next trial sample."""
        return self._k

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
        self._record = np.zeros((5, r.size))
        self._record[0] = r
        self._record[3] = f
        self._meta = dict(meta or {})
        self._meta.update(samples=int(r.size), rejected=0, lost=0, late=0, aborted=False,
                          saturated=0, homing_samples=0)
        self._home, self._home_k = [], 0
        h = self.homing
        if h is not None and abs(self.last_measurement - r[0]) > h.threshold:
            velocity = (self.last_measurement - self.previous_measurement) / h.sample_time
            home = homing_reference(self.last_measurement, velocity, float(r[0]),
                                    h.sample_time, h.acceleration, h.settle)
            self._home = home.tolist()
            self._meta.update(homing_samples=len(self._home),
                              homed_from=float(self.last_measurement))

    def _limit(self, u):
        if u > self.u_max:
            return self.u_max, True
        if u < -self.u_max:
            return -self.u_max, True
        return u, False

    def step(self, y):
        """
        Compute the command for one encoder sample.

        Parameters
        ----------
        y : float
            Encoder reading y_k [m]. A non-finite reading is rejected: the last
            command is held and the sample counted.

        Returns
        -------
        float
            Command u_k [A], finite and within ``u_max``.

        """
        y = float(y)
        if not math.isfinite(y):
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
        self.previous_measurement, self.last_measurement = self.last_measurement, y
        if self._ramp > 0:
            self._ramp -= 1
            u = self._ramp_from * self._ramp / self.ramp_samples
            self.last_command = u
            if self._ramp == 0:  # catch the stage where it is: regulate there
                self.hold_position = y
                self.feedback.reset()
            return u
        if self._home_k < len(self._home):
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
        if self._k >= self._n:
            u, _ = self._limit(self.feedback.update(self.hold_position - y))
            self.last_command = u
            return u
        k = self._k
        r_k = self._r[k]
        e = r_k - y
        u, sat = self._limit(self.feedback.update(e) + self._f[k])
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
            self._abort(u)
        return u

    @property
    def recording(self):
        """Tell whether the next sample goes into the trial record."""
        return self._k < self._n and not self.homing_active

    def count_late(self):
        """Count a recorded sample (``recording`` before its step) answered too late."""
        if self._record is not None:
            self._meta['late'] += 1

    def count_lost(self, n):
        """Count encoder samples of the running trial that never arrived."""
        if self._k < self._n and not self.homing_active:
            self._meta['lost'] += int(n)

    def stall(self):
        """End the running trial now: its encoder samples stopped coming."""
        if self.active:
            self._meta['abort_reason'] = 'stalled: no encoder samples (is the plant running?)'
            self._home_k = len(self._home)
            self._abort(self.last_command)
            self._ramp = 0
            self.last_command = 0.0
            self.hold_position = self.last_measurement

    def _abort(self, u):
        self._meta.setdefault('abort_reason', 'tracking error beyond error_limit')
        self._meta['aborted'] = True
        self._meta['samples_run'] = self._k
        self._n = self._k
        self._ramp = self.ramp_samples
        self._ramp_from = u
        self.feedback.reset()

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
        self._record = None
        return TrialRecord(signals=signals, meta=self._meta)


def run_trial(plant, controller, r, f, meta=None):
    """
    Simulate one trial sample by sample.

    Parameters
    ----------
    plant : wirebonder_ff.core.plant.HammersteinPlant
        The plant; its state carries over from the previous trial.
    controller : ServoController
        The controller; its state carries over too.
    r, f : numpy.ndarray
        Reference [m] and feedforward [A].
    meta : dict, optional
        Metadata for the record.

    Returns
    -------
    TrialRecord
        The trial.

    """
    controller.begin_trial(r, f, meta)
    while controller.active:
        plant.advance(controller.step(plant.measurement))
    return controller.take_record()


class ClosedLoop:
    """
    Plant plus controller, run trial after trial (the offline node set).

    Parameters
    ----------
    plant : wirebonder_ff.core.plant.HammersteinPlant
        The simulated machine.
    controller : ServoController
        The controller.
    sample_time : float
        Ts [s].

    """

    def __init__(self, plant, controller, sample_time):
        self.plant = plant
        self.controller = controller
        self.sample_time = float(sample_time)
        self.trials = 0

    def run(self, r, spec):
        """
        One trial with a feedforward spec, as ``/controller/start_trial`` does.

        Parameters
        ----------
        r : numpy.ndarray
            Reference [m].
        spec : FeedforwardSpec
            The feedforward.

        Returns
        -------
        TrialRecord
            The trial.

        """
        f, clipped = compute_feedforward(spec, r, self.sample_time)
        self.trials += 1
        rec = run_trial(self.plant, self.controller, r, f,
                        {'trial_id': self.trials, 'feedforward': spec.mode})
        rec.meta['clipped'] = clipped
        return rec
