"""
Trials: their record, and the closed loop of plant and servo controller that runs them.

:func:`run_trial` closes the loop of a
:class:`~wirebonder_ff.core.servo.ServoController` with the
:class:`~wirebonder_ff.core.plant.HammersteinPlant` sample by sample, in the
same order as the node set in lockstep (the plant's reading ``y_k``, the
controller's ``u_k``, the plant's advance to ``k + 1``), so the offline core and
the nodes produce the same trials for the same seed. Between the two sits the
loop delay (:class:`CommandDelay`, ``servo.delay_samples`` = d): the command
answering ``y_k`` is applied over ``[t_k+d, t_k+d+1]``, in both node modes
(realtime needs d >= 1: a command arrives after the sample it answers).
"""

from dataclasses import dataclass, field

import numpy as np

from .feedforward import compute_feedforward

__all__ = ['CommandDelay', 'TrialRecord', 'run_trial', 'ClosedLoop']


class CommandDelay:
    """
    The loop delay: a ring buffer of d commands between controller and plant.

    ``push(u_k)`` returns the command applied over ``[t_k, t_k+1]``, i.e.
    ``u_k-d`` (zero before the first d commands: the amplifier is off). With
    d = 0 it returns ``u_k``. No allocation per sample.

    Parameters
    ----------
    delay_samples : int
        d [samples], >= 0.

    """

    def __init__(self, delay_samples):
        d = int(delay_samples)
        if d != delay_samples or d < 0:
            raise ValueError(f'delay_samples = {delay_samples!r} must be an integer >= 0')
        self.delay_samples = d
        self.applied = 0.0  # the command applied over the last interval [A]
        self._line = [0.0] * d
        self._index = 0

    def push(self, u):
        """Take the newest command u_k [A]; return the one applied now [A]."""
        line = self._line
        if not line:
            self.applied = u
            return u
        i = self._index
        out = line[i]
        line[i] = u
        self._index = (i + 1) % len(line)
        self.applied = out
        return out


@dataclass
class TrialRecord:
    """
    One trial: signals (rows r, y, e, f, u, u_applied; shape ``(6, N)``) and metadata.

    Attributes
    ----------
    signals : numpy.ndarray
        ``[r, y, e, f, u, u_applied]`` [m, m, m, A, A, A]: ``u_applied[k]`` is the
        current the plant applied in place of ``u[k]`` (over ``[t_k+d, t_k+d+1]``,
        as it reported it; ``u[k]`` where no report came). A record of 5 rows
        (before u_applied) reads ``u_applied`` as ``u``.
    meta : dict
        ``trial_id``, ``task_id``, ``samples``, ``rejected`` (bad encoder samples),
        ``lost`` (encoder samples that never arrived, realtime; their indices in
        ``lost_at``), ``late`` (samples whose command the plant did not apply),
        ``aborted``
        (error limit or stall; ``abort_reason``), ``clipped`` (feedforward samples
        at the atanh domain guard), ``saturated`` (samples at u_max).

    """

    signals: np.ndarray
    meta: dict = field(default_factory=dict)

    ROWS = ('r', 'y', 'e', 'f', 'u', 'u_applied')

    def __getattr__(self, name):
        """Rows by name: ``record.e`` is ``record.signals[2]``."""
        if name in TrialRecord.ROWS:
            i = TrialRecord.ROWS.index(name)
            signals = self.__dict__['signals']
            return signals[i if i < signals.shape[0] else 4]
        raise AttributeError(name)

    @property
    def rms_error(self):
        """Root-mean-square tracking error [m]."""
        e = self.signals[2]
        return float(np.sqrt(np.mean(e * e)))


def run_trial(plant, controller, r, f, meta=None, delay=None):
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
    delay : CommandDelay, optional
        The loop delay (its state carries over); None: no delay (d = 0).

    Returns
    -------
    TrialRecord
        The trial.

    """
    controller.begin_trial(r, f, meta)
    delay = CommandDelay(0) if delay is None else delay
    push, step = delay.push, controller.step
    while controller.active:  # the plant reports what it applied, as its node does
        plant.advance(push(step(plant.measurement, delay.applied)))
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
    delay_samples : int
        The loop delay d [samples] (``servo.delay_samples``), >= 0.
    gains : wirebonder_ff.core.feedback.PidGains, optional
        The controller's feedback gains, for a feedforward refined on its model
        loop (``FeedforwardSpec.refine_iterations``).

    """

    def __init__(self, plant, controller, sample_time, delay_samples=0, gains=None):
        self.plant = plant
        self.controller = controller
        self.gains = gains
        self.sample_time = float(sample_time)
        self.delay = CommandDelay(delay_samples)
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
        f, clipped = compute_feedforward(spec, r, self.sample_time, self.delay.delay_samples,
                                         self.gains, self.controller.u_max)
        self.trials += 1
        rec = run_trial(self.plant, self.controller, r, f,
                        {'trial_id': self.trials, 'feedforward': spec.mode}, self.delay)
        rec.meta['clipped'] = clipped
        return rec
