"""
Trials: their record, and the closed loop of plant and servo controller that runs them.

:func:`run_trial` closes the loop of a
:class:`~wirebonder_ff.core.servo.ServoController` with the
:class:`~wirebonder_ff.core.plant.HammersteinPlant` sample by sample, in the
same order as the node set in lockstep (the plant's reading ``y_k``, the
controller's ``u_k``, the plant's advance to ``k + 1``), so the offline core and
the nodes produce the same trials for the same seed.
"""

from dataclasses import dataclass, field

import numpy as np

from .feedforward import compute_feedforward

__all__ = ['TrialRecord', 'run_trial', 'ClosedLoop']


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
