"""
The trial backend of the offline core: plant and servo controller in one process.

:class:`SimulationBackend` runs trials of a task through a
:class:`~wirebonder_ff.core.trials.ClosedLoop` of the simulated machine and the
same :class:`~wirebonder_ff.core.servo.ServoController` the ``controller`` node
runs, built from the same parameters; it is the backend of
:class:`~wirebonder_ff.core.learning.FeedforwardLearner` offline (``reproduce
--offline``, the tests), where the ``ilc_learner`` node uses the controller.
"""

from .config import servo_from
from .feedforward import FeedforwardSpec
from .plant import HammersteinPlant
from .reference import task_reference
from .trials import ClosedLoop

__all__ = ['SimulationBackend']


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
        self.delay_samples = config['controller']['servo.delay_samples']
        controller = servo_from(config['controller'], self.sample_time)
        self.loop = ClosedLoop(HammersteinPlant(config.plant), controller, self.sample_time,
                               self.delay_samples, self.gains)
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

    def run_excitation(self, reference, feedforward):
        """
        Run one excitation trial: a given reference and feedforward, not the task's.

        Parameters
        ----------
        reference, feedforward : numpy.ndarray
            r [m] and f [A], shape ``(N,)``, finite (e.g. from
            :func:`~wirebonder_ff.core.excitation.design_excitation`).

        Returns
        -------
        wirebonder_ff.core.trials.TrialRecord
            The trial; ``meta['excitation']`` is True. The task of the next
            :meth:`run` is unchanged.

        """
        spec = FeedforwardSpec(mode='ilc', signal=tuple(float(v) for v in feedforward))
        rec = self.loop.run(reference, spec)
        rec.meta['excitation'] = True
        return rec
